"""Headless MuJoCo rendering shared by every suite.

``MUJOCO_GL`` must be chosen before mujoco creates a context: ``egl`` (Mesa llvmpipe on a CPU machine,
the GPU driver elsewhere) first, ``osmesa`` as the fallback.  One fast, fixed set of render settings is
used by every suite and recorded in every result (``RENDER_SETTINGS``).
"""
from __future__ import annotations

import os
import sys

import numpy as np

from bench.errors import UserError

#: Settings that change pixels: recorded with every frame cache key and every record.
#: ``mesh_lod`` (suites/mesh_lod.py): frames of at most ``max_size`` px, for suites that ask for it, render a
#: copy of the model with every mesh above ``max_faces`` faces decimated and primitives tessellated more
#: coarsely (``quality``: MuJoCo's vis.quality fields, defaults 28/16/4); larger frames render the
#: simulator's own model.  Measured on MetaWorld at 64 px, one thread: 7-8.5 -> 2.2-2.5 ms per frame, 0.8-0.9
#: grey levels mean absolute difference (max_faces 500: ~2 ms, 1.3-1.6 grey levels).
RENDER_SETTINGS = {"offsamples": 0, "shadows": False, "reflections": False, "skybox": True,
                   "mesh_lod": {"max_size": 128, "max_faces": 1000,
                                "quality": {"numslices": 12, "numstacks": 6, "numquads": 2}}}

_BACKENDS = ("egl", "osmesa")


#: What mujoco's gl_context accepts as MUJOCO_GL on any platform (glfw, glx, wgl, cgl need a display).
_KNOWN_GL = (*_BACKENDS, "glfw", "glx", "wgl", "cgl", "enable", "enabled", "on", "true", "1", "",
             "disable", "disabled", "off", "false", "0")


def check_gl_setting() -> None:
    """A MUJOCO_GL that mujoco would refuse at its first frame, refused before any work."""
    chosen = os.environ.get("MUJOCO_GL")
    if chosen is not None and chosen.lower().strip() not in _KNOWN_GL:
        raise UserError(f"MUJOCO_GL={chosen!r} is not a rendering backend mujoco knows",
                        "use MUJOCO_GL=egl (headless, the default) or osmesa (its fallback)")


def ensure_gl_backend() -> str:
    """Pick MUJOCO_GL (respecting the user's choice) and check that a context can be created."""
    chosen = os.environ.get("MUJOCO_GL")
    if chosen is None:
        os.environ["MUJOCO_GL"] = chosen = "egl"
    # Mesa's llvmpipe: one raster thread per renderer.  Parallelism comes from worker processes, and
    # extra raster threads per process only contend for the same cores (measured: 6.2 vs 8.1 ms/frame).
    os.environ.setdefault("LP_NUM_THREADS", "1")
    os.environ.setdefault("PYOPENGL_PLATFORM", chosen if chosen in _BACKENDS else "")
    _preload_triton()
    return chosen


def _preload_triton() -> None:
    """Triton ships its own LLVM; imported after Mesa's llvmpipe has loaded the system's, it kills the
    process with a segfault (measured: render a frame, then ``import diffusers`` -> torch._dynamo ->
    triton).  torch imports it lazily, so load it before the first GL context."""
    import importlib.util

    if "triton" not in sys.modules and importlib.util.find_spec("triton") is not None:
        try:
            import triton  # noqa: F401
        except Exception:  # noqa: BLE001 - a broken triton only matters to code that needs it
            pass


class Renderer:
    """An offscreen renderer bound to one (model, data); frames come back upright per ``orientation``."""

    def __init__(self, model, data, size: int, camera: str | int, orientation: str = "none"):
        ensure_gl_backend()
        import mujoco

        self._mujoco = mujoco
        self.model, self.data = model, data
        self.size = int(size)
        self.camera = camera
        self.orientation = orientation
        # Multisampling dominates CPU rendering time; turn it off before the first context is made.
        model.vis.quality.offsamples = RENDER_SETTINGS["offsamples"]
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.size)
        try:
            self._renderer = mujoco.Renderer(model, self.size, self.size)
        except Exception as e:  # noqa: BLE001 - any GL failure means the same fix
            raise UserError(
                f"headless rendering failed with MUJOCO_GL={os.environ.get('MUJOCO_GL')}: {e}",
                "install Mesa's EGL (apt-get install libegl1 libgl1-mesa-dri) or OSMesa (apt-get install "
                "libosmesa6) and set MUJOCO_GL=egl or MUJOCO_GL=osmesa",
            ) from e
        scn = self._renderer.scene
        scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = RENDER_SETTINGS["shadows"]
        scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = RENDER_SETTINGS["reflections"]
        scn.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = RENDER_SETTINGS["skybox"]

    def render(self) -> np.ndarray:
        self._renderer.update_scene(self.data, camera=self.camera)
        scn = self._renderer.scene
        scn.flags[self._mujoco.mjtRndFlag.mjRND_SHADOW] = RENDER_SETTINGS["shadows"]
        scn.flags[self._mujoco.mjtRndFlag.mjRND_REFLECTION] = RENDER_SETTINGS["reflections"]
        img = self._renderer.render()
        if self.orientation == "rot180":
            img = img[::-1, ::-1]
        elif self.orientation == "flipud":
            img = img[::-1]
        return np.ascontiguousarray(img)

    def close(self) -> None:
        if getattr(self, "_renderer", None) is not None:
            self._renderer.close()
            self._renderer = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter teardown
            pass


class CameraFrames:
    """One task camera's renderers, one per frame size, made on first use and closed together.

    With ``lod_xml`` (the XML the model was compiled from), small frames come from a decimated render copy
    of the model that mirrors the simulator's state before every frame (``RENDER_SETTINGS["mesh_lod"]``).
    """

    def __init__(self, model, data, camera: str | int, orientation: str = "none", lod_xml: str | None = None):
        self.model, self.data, self.camera, self.orientation = model, data, camera, orientation
        self.lod_xml = lod_xml
        self._lod = None
        self._by_size: dict[int, Renderer] = {}

    def uses_lod(self, size: int) -> bool:
        return self.lod_xml is not None and size <= RENDER_SETTINGS["mesh_lod"]["max_size"]

    def _lod_view(self):
        if self._lod is None:
            from suites.mesh_lod import LodView

            lod = RENDER_SETTINGS["mesh_lod"]
            self._lod = LodView(self.model, self.data, self.lod_xml, lod["max_faces"], lod.get("quality"))
        return self._lod

    def render(self, size: int) -> np.ndarray:
        lod = self._lod_view() if self.uses_lod(size) else None
        if size not in self._by_size:
            model, data = (lod.model, lod.data) if lod else (self.model, self.data)
            self._by_size[size] = Renderer(model, data, size, self.camera, self.orientation)
        if lod:
            lod.sync()
        return self._by_size[size].render()

    def close(self) -> None:
        for r in self._by_size.values():
            r.close()
        self._by_size.clear()


def _state_spec():
    import mujoco

    s = mujoco.mjtState
    # Physics (time, qpos, qvel, act, ...) plus mocap targets: everything that decides what a frame shows.
    return int(s.mjSTATE_FULLPHYSICS) | int(s.mjSTATE_MOCAP_POS) | int(s.mjSTATE_MOCAP_QUAT)


def physics_state(model, data) -> np.ndarray:
    import mujoco

    spec = _state_spec()
    out = np.empty(mujoco.mj_stateSize(model, spec), dtype=np.float64)
    mujoco.mj_getState(model, data, out, spec)
    return out


def set_physics_state(model, data, state: np.ndarray) -> None:
    import mujoco

    mujoco.mj_setState(model, data, np.asarray(state, dtype=np.float64), _state_spec())
    mujoco.mj_forward(model, data)
