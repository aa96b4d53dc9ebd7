"""benchmarks/flops.py's FLOP counting: the CPU's fused attention kernels are counted, not skipped."""
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
from flops import category, count_flops  # noqa: E402


def test_cpu_flash_attention_forward_and_backward_are_counted():
    b, h, s, d = 2, 3, 64, 16
    q, k, v = (torch.randn(b, h, s, d, requires_grad=True) for _ in range(3))

    def attention():
        out = torch.nn.functional.scaled_dot_product_attention(q, k, v)
        out.sum().backward()

    total, by_op = count_flops(attention, by_op=True)
    forward = 4 * b * h * s * s * d  # Q K^T and P V, 2 FLOPs a multiply-add
    assert by_op["_scaled_dot_product_flash_attention_for_cpu"] == forward
    assert by_op["_scaled_dot_product_flash_attention_for_cpu_backward"] == forward * 5 // 2
    assert total == forward * 7 // 2
    assert {category(op) for op in by_op} == {"attention"}


def test_convolution_and_matmul_counts_land_in_their_categories():
    conv, lin = torch.nn.Conv2d(3, 8, 3), torch.nn.Linear(8, 4)
    x = torch.randn(1, 3, 10, 10)
    _, by_op = count_flops(lambda: lin(conv(x).mean((2, 3))), by_op=True)
    assert by_op["convolution"] == 2 * 8 * 3 * 9 * 8 * 8
    assert {category(op) for op in by_op} == {"conv", "matmul"}
