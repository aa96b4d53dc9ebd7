"""Rows of the paper's Table A (different diffusion backbones on Adroit): SVD and SD 3.0.

Both sit beside SCR in the table, so both are read the SCR way: frozen, without a learned condition.  SVD
takes no text at all (its released models condition on an image; ``encoders/svd.py`` feeds each frame its
own CLIP image embedding); SD 3 gets the null condition (the empty prompt through its three text
encoders, ``encoders/sd3.py``).  SD 3 with a text condition is the ad-hoc pairing ``sd3+text-simple``.
"""
from bench.methods import Method
from bench.registry import METHODS

METHODS.register(Method(
    name="svd", encoder="svd", label="Video Diffusion",
    description="Stable Video Diffusion U-Net, d+m features as SCR (paper Table A); each frame is a one-frame "
                "clip conditioned on its own CLIP image embedding and VAE latent (encoders/svd.py).",
))
METHODS.register(Method(
    name="sd3", encoder="sd3", condition="null", label="Diffusion Transformer",
    description="Stable Diffusion 3 medium MM-DiT, image tokens of the last joint block as a map (paper Table A: "
                "'the last layer'), null condition through its CLIP-L, CLIP-G and T5 encoders (encoders/sd3.py).",
))
