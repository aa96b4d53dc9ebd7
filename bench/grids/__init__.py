"""Named table grids: which methods on which tasks make each table of the paper.

A ``Grid`` is the registered, typed description of one paper table: its rows (method name + the paper's row
label and descriptive columns), its columns grouped by suite (each group with a per-suite mean), its caption
and the paper table it mirrors.  ``bench sweep NAME`` expands a grid into runs and ``bench table NAME``
renders it from records.  Rows whose method (or columns whose task) is not registered stay in the grid and
are shown as missing: they are never filled.

The paper's own numbers for every grid of the paper are data in ``results/paper/<grid>.csv``
(transcriptions, not measurements); row method names and task names there match the grids here.

The paper's grids are registered here, in the paper's order.  A grid of your own is one more file in this
package (``bench/grids/<name>.py``, found by name like every plugin) that registers a ``Grid``; it can reuse
this module's rows and column groups, e.g. Table 1's rows plus a row for a new method
(``t1 = GRIDS.get("table1")``, then ``Grid(name="mine", caption=..., rows=(*t1.rows, Row("my-method", "Mine",
("SD 1.5",))), groups=t1.groups, info_columns=t1.info_columns)``); without ``paper_table`` it is a table of
one's own, with no paper numbers to compare.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from bench.registry import Registry


@dataclass(frozen=True)
class Row:
    #: Registered method name (``bench list methods``); may be unregistered: the row is then shown missing.
    method: str
    #: The paper's row label (plain text; escaped for LaTeX unless ``latex`` is given).
    label: str
    #: The paper's descriptive cells for this row, one per ``Grid.info_columns`` (e.g. the backbone).
    info: tuple[str, ...] = ()
    #: Row label in LaTeX when plain escaping is not what the paper prints (e.g. ``\texttt{down\_1}``).
    latex: str = ""


@dataclass(frozen=True)
class Group:
    """Columns of one suite, followed by their mean when ``mean`` is set."""

    #: Suite key (``TaskSpec.suite``) or a pseudo-suite for settings this bench lacks (LIBERO).
    suite: str
    #: Group header as printed in the paper.
    label: str
    #: Registered task names, in the paper's column order.
    tasks: tuple[str, ...]
    #: Column headers as printed in the paper, one per task.
    labels: tuple[str, ...]
    mean: bool = True

    def __post_init__(self):
        if len(self.tasks) != len(self.labels):
            raise ValueError(f"group {self.label!r}: {len(self.tasks)} tasks but {len(self.labels)} labels")


@dataclass(frozen=True)
class Grid:
    name: str
    caption: str
    rows: tuple[Row, ...]
    groups: tuple[Group, ...]
    #: The paper table it mirrors ("Table 1", appendix "Table A", ...) and that table's LaTeX label; empty for
    #: a table of one's own, which then has no paper numbers (``results/paper/<name>.csv``) to be compared with.
    paper_table: str = ""
    paper_label: str = ""
    #: Headers of the descriptive columns between the row label and the scores (e.g. "Backbone").
    info_columns: tuple[str, ...] = ()
    #: Header of the row-label column.
    row_header: str = "Methods"
    #: A ``\midrule`` is drawn before each of these row indices (the paper's row sections).
    rules_before: tuple[int, ...] = ()
    #: "score": methods x tasks of the task metric; "efficiency": parameter counts and latency per method.
    kind: Literal["score", "efficiency"] = "score"
    #: Measured columns added after ``info_columns``: "learnable" = learnable encoder + condition
    #: parameters, from the records (the paper's "# learn. params." of Table 3).
    measured_columns: tuple[str, ...] = ()
    #: LaTeX table environment and width, as in the paper.
    wide: bool = False
    notes: str = ""

    def __post_init__(self):
        for row in self.rows:
            if len(row.info) != len(self.info_columns):
                raise ValueError(f"grid {self.name}: row {row.method} has {len(row.info)} info cells, "
                                 f"expected {len(self.info_columns)}")

    @property
    def in_paper(self) -> bool:
        return bool(self.paper_table)

    @property
    def source(self) -> str:
        """What the grid mirrors, for titles: "Table 1 of the paper", or that it is one's own."""
        return f"{self.paper_table} of the paper" if self.in_paper else "a table of its own, not in the paper"

    @property
    def title(self) -> str:
        return f"{self.name} ({self.paper_table})" if self.in_paper else f"{self.name} (not in the paper)"

    @property
    def methods(self) -> tuple[str, ...]:
        return tuple(r.method for r in self.rows)

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(t for g in self.groups for t in g.tasks)

    def suite_of(self, task: str) -> str:
        for g in self.groups:
            if task in g.tasks:
                return g.suite
        raise KeyError(task)

    def row(self, method: str) -> Row:
        for r in self.rows:
            if r.method == method:
                return r
        raise KeyError(method)


class _Grids(Registry):
    """``bench.registry.Registry`` for grids, listed in the paper's order rather than alphabetically."""

    def names(self) -> list[str]:
        self._discover()
        return list(self._entries)


GRIDS: Registry = _Grids("table", __name__, "list them with `bench table --list`")

# --- columns -------------------------------------------------------------------------------------------
DMC_TASKS = ("walker-stand", "walker-walk", "reacher-easy", "cheetah-run", "finger-spin")
METAWORLD_TASKS = ("assembly", "bin-picking", "button-press-topdown", "drawer-open", "hammer")
ADROIT_TASKS = ("pen", "relocate")

DMC = Group("dmc", "DeepMind Control", DMC_TASKS, ("Stand", "Walk", "Reacher", "Cheetah", "Finger"))
DMC_LONG = Group("dmc", "DeepMind Control", DMC_TASKS,
                 ("Walker-stand", "Walker-walk", "Reacher-easy", "Cheetah-run", "Finger-spin"))
METAWORLD = Group("metaworld", "MetaWorld", METAWORLD_TASKS, ("Assembly", "Bin-picking", "Button", "Drawer", "Hammer"))
ADROIT = Group("adroit", "Adroit", ADROIT_TASKS, ("Pen", "Relocate"))

# --- rows ----------------------------------------------------------------------------------------------
_MAIN = (
    Row("clip", "CLIP", ("ViT-L/16",)),
    Row("vc1", "VC-1", ("ViT-L/16",)),
    Row("scr", "SCR", ("SD 1.5",)),
    Row("text-simple", "Text (Simple)", ("SD 1.5",)),
    Row("text-caption", "Text (Caption)", ("SD 1.5",)),
    Row("coop", "CoOp", ("SD 1.5",)),
    Row("tadp", "TADP", ("SD 1.5",)),
    Row("orca", "ORCA (Ours)", ("SD 1.5",), latex=r"\textbf{ORCA (Ours)}"),
)
_ORCA = Row("orca", "ORCA (Ours)", latex=r"\textbf{ORCA (Ours)}")
_SEEDS = "averaged over seeds with their standard deviation"

GRIDS.register(Grid(
    name="table1", paper_table="Table 1", paper_label="tab:combined_results",
    caption=("Vision-based robot policy learning on DeepMind Control and MetaWorld: normalized score for "
             f"DeepMind Control and success rates (%) for MetaWorld, {_SEEDS}."),
    rows=_MAIN, groups=(DMC, METAWORLD), info_columns=("Backbone",), rules_before=(7,), wide=True,
))
GRIDS.register(Grid(
    name="table2", paper_table="Table 2", paper_label="tab:adroit",
    caption=f"Vision-based robot policy learning on Adroit: success rates (%) {_SEEDS}.",
    rows=_MAIN, groups=(ADROIT,), info_columns=("Backbone",), rules_before=(7,),
))
GRIDS.register(Grid(
    name="table3", paper_table="Table 3", paper_label="tab:finetune",
    caption=("Comparison to fine-tuning VC-1 and SCR on Adroit (full fine-tuning, RoboAdapter, LoRA): learnable "
             f"encoder and condition parameters and success rates (%) {_SEEDS}."),
    rows=(
        Row("vc1", "VC-1"),
        Row("vc1-finetune", "+ Fine-tuning"),
        Row("vc1-roboadapter", "+ RoboAdapter"),
        Row("scr", "SCR"),
        Row("scr-finetune", "+ Fine-tuning"),
        Row("scr-lora", "+ LoRA"),
        _ORCA,
    ),
    groups=(ADROIT,), measured_columns=("learnable",), rules_before=(3, 6),
    notes="The paper prints '-' as the learnable parameters of the frozen encoders.",
))
GRIDS.register(Grid(
    name="table4", paper_table="Table 4", paper_label="tab:ablations",
    caption=("Components analysis of the task prompt p_t and the visual prompt p_v on DeepMind Control: "
             f"normalized score {_SEEDS}."),
    rows=(
        Row("scr", "SCR (neither)", ("", "")),
        Row("orca-pt", "p_t only", ("\u2713", "")),
        Row("orca-pv", "p_v only", ("", "\u2713")),
        Row("orca", "ORCA (p_t + p_v)", ("\u2713", "\u2713")),
    ),
    groups=(DMC,), info_columns=("p_t", "p_v"), row_header="Methods",
    notes="The paper's Table 4 has no row-label column: its rows are the p_t / p_v check marks.",
))
# Layer rows: ORCA with features of a single U-Net block (the paper's d + m row is ORCA itself).
_LAYERS = ("down_1", "down_2", "down_3", "mid", "up_0", "up_1", "up_2")
LAYER_METHODS = tuple(f"orca-{layer.replace('_', '')}" for layer in _LAYERS)
GRIDS.register(Grid(
    name="table5", paper_table="Table 5", paper_label="tab:layer",
    caption=("Layer selection: ORCA with features of individual U-Net blocks on DeepMind Control; d + m "
             f"concatenates the down and mid blocks. Normalized score {_SEEDS}."),
    rows=tuple(Row(m, layer, latex=r"\texttt{" + layer.replace("_", r"\_") + "}")
               for m, layer in zip(LAYER_METHODS, _LAYERS))
    + (Row("orca", "d + m", latex=r"\texttt{d} + \texttt{m}"),),
    groups=(DMC,), row_header="Layer", rules_before=(7,),
))
GRIDS.register(Grid(
    name="backbones", paper_table="Table A", paper_label="tab:backbones",
    caption=f"Different diffusion backbones on Adroit: success rates (%) {_SEEDS}.",
    rows=(
        *_MAIN[:3],  # CLIP, VC-1, SCR
        Row("svd", "Video Diffusion", ("SVD",)),
        Row("sd3", "Diffusion Transformer", ("SD 3.0",)),
        _MAIN[-1],  # ORCA
    ),
    groups=(ADROIT,), info_columns=("Backbone",), rules_before=(2, 5),
))
GRIDS.register(Grid(
    name="libero", paper_table="Table B", paper_label="tab:libero",
    caption=("LIBERO-Long: single-task success rates (%) on three tasks and the multi-task mean (one policy "
             "trained on all three)."),
    rows=(Row("vc1", "VC-1"), Row("siglip", "SigLIP"), Row("scr", "SCR"), _ORCA),
    groups=(
        Group("libero", "Single-task", ("libero-kitchen-3", "libero-living-1", "libero-study-1"),
              ("KITCHEN-3", "LIVING-1", "STUDY-1")),
        Group("libero-multi", "Multi-task", ("libero-long-multitask",), ("Mean",), mean=False),
    ),
    rules_before=(3,),
    notes=("Single-task columns: one policy per task, trained on this bench's scripted demonstrations (LIBERO's "
           "human ones cannot be downloaded here; `bench demos import` reads them). Multi-task: one shared policy "
           "trained on the three tasks' demonstrations (`libero-long-multitask`, bench/multitask.py), its cell the "
           "mean over the three tasks of each task's success; the task reaches the policy through the condition "
           "(ORCA: a learnable task prompt per task, visual-prompt projection shared; VC-1, SigLIP and SCR's null "
           "prompt tell it nothing beyond the frames). Per-task multi-task numbers are in the records (per_task)."),
))
GRIDS.register(Grid(
    name="visual-prompt", paper_table="Table C", paper_label="tab:ablation",
    caption=("Vision encoder E_V of the visual prompts (DINOv2 in ORCA) replaced by SigLIP, CLIP or the "
             f"SD-VAE, on Adroit: success rates (%) {_SEEDS}."),
    rows=(
        Row("orca-pt", "w/o vision encoder"),
        Row("orca-siglip", "+ SigLIP"),
        Row("orca-clip", "+ CLIP"),
        Row("orca-sdvae", "+ SD-VAE"),
        _ORCA,
    ),
    groups=(ADROIT,), rules_before=(4,),
    notes="'w/o vision encoder' is read as ORCA with the task prompt only (orca-pt).",
))
GRIDS.register(Grid(
    name="timesteps", paper_table="Table D", paper_label="tab:timesteps",
    caption=f"Diffusion timestep t of ORCA's features on DeepMind Control: normalized score {_SEEDS}.",
    rows=(Row("orca-t200", "200"), Row("orca-t100", "100"),
          Row("orca", "0 (Default)", latex=r"\textbf{0} (Default)")),
    groups=(DMC_LONG,), row_header="Timestep", rules_before=(2,),
))
GRIDS.register(Grid(
    name="encoders", paper_table="Table E", paper_label="tab:rep",
    caption=("Stronger pre-trained visual representations (DINOv2, SigLIP, Theia) on DeepMind Control: "
             f"normalized score {_SEEDS}."),
    rows=(Row("dinov2", "DINOv2"), Row("siglip", "SigLIP"), Row("theia", "Theia"), _ORCA),
    groups=(DMC_LONG,), row_header="Method", rules_before=(3,),
))
GRIDS.register(Grid(
    name="efficiency", paper_table="Table F", paper_label="tab:efficiency",
    caption=("Efficiency: total parameters of the representation (#Params), its learnable parameters "
             "(#Learnable) and latency per frame (Time)."),
    rows=(Row("vc1", "VC-1"), Row("scr", "SCR"), Row("orca", "Ours")),
    # Parameter counts do not depend on the task; one Adroit task gives records to read them from.
    groups=(Group("adroit", "Adroit", ("pen",), ("Pen",), mean=False),),
    kind="efficiency",
))


def get_grid(name: str) -> Grid:
    return GRIDS.get(name)


def resolve(names: list[str] | tuple[str, ...]) -> list[Grid]:
    """Grid names (or "all") -> grids, in order, without duplicates."""
    out: list[Grid] = []
    for name in names:
        for grid in (list(GRIDS) if name == "all" else [GRIDS.get(name)]):
            if grid not in out:
                out.append(grid)
    return out
