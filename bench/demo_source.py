"""Where a run's demonstrations come from: ``profile.demo_source`` (``bench run --demos``).

* "generated" (default): the task's expert episodes made here (``data/demos/<task>.npz``), stored as
  simulator states and re-rendered at the profile's frame size.
* "imported": official CortexBench episodes read by ``bench demos import`` (``suites.cortexbench``,
  ``data/demos/imported/<task>.npz``).  They carry their own frames, which cannot be re-rendered (DMC's
  pickles hold physics states, the others none), so the stored images are used as they are, resized to the
  profile's frame size; ``bench.frames`` keys its cache on them.  Nothing else changes: same policy,
  budgets and online evaluation in this bench's simulator.

An imported episode becomes an ``Episode``: ``obs`` = the episode's proprioception (``proprio`` /
``gripper_proprio`` when the file has it) in the task's first ``proprio_dim`` columns, then CortexBench's
``observations``; ``states`` = DMC's ``internal_state`` (else empty); success flags unknown (False).  Only
pixel encoders can train on them: the state layout is CortexBench's, not this bench's simulator's.
The orientation of the stored frames is CortexBench's, not re-checked against ``TaskSpec.orientation``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.errors import UserError
from suites.demos import DemoSet, Episode

SOURCES = ("generated", "imported")


@dataclass
class ImportedEpisode(Episode):
    #: (T, S, S, 3) uint8 frames at the run's size (``bench.frames.render_episode`` returns them).
    images: np.ndarray | None = None


class ImportedDemoSet(DemoSet):
    def checksum(self) -> str:
        """Covers the frames too: they are the demonstrations' content here."""
        from bench.io import arrays_checksum

        return arrays_checksum({**self.arrays(), "images": np.concatenate([e.images for e in self.episodes])})


def resize_frames(images: np.ndarray, size: int) -> np.ndarray:
    """uint8 (T, H, W, 3) -> (T, size, size, 3), antialiased bilinear (as the encoders resize)."""
    if images.shape[1:3] == (size, size):
        return images
    import torch
    import torch.nn.functional as F

    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float()
    x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    return x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous().numpy()


def imported_demoset(spec, n: int, size: int) -> ImportedDemoSet:
    """The first ``n`` imported CortexBench episodes of ``spec`` as a demo set with frames of ``size``."""
    from suites.cortexbench import load_imported

    imported = load_imported(spec.name)
    if n > len(imported):
        raise UserError(f"task {spec.name!r} has {len(imported)} imported demonstrations, {n} were asked for",
                        f"import a file with more episodes (`bench demos import FILE --task {spec.name}`) "
                        "or lower profile.demos")
    episodes = []
    for e in range(n):
        ep = imported.episode(e)
        t = int(ep["actions"].shape[0])
        obs = ep["observations"].reshape(t, -1).astype(np.float32)
        pd = int(spec.proprio_dim)
        if pd and "proprio" in ep:
            if ep["proprio"].shape[1] < pd:
                raise UserError(f"imported episodes of {spec.name!r} have {ep['proprio'].shape[1]} proprioception "
                                f"entries, the task uses {pd}", "import the file under the task it was recorded on")
            obs = np.concatenate([ep["proprio"][:, :pd].astype(np.float32), obs], axis=1)
        elif obs.shape[1] < pd:
            raise UserError(f"imported observations of {spec.name!r} have {obs.shape[1]} entries, the task's "
                            f"proprioception needs {pd}", "import the file under the task it was recorded on")
        states = ep.get("internal_state", np.zeros((t, 0))).astype(np.float64)
        episodes.append(ImportedEpisode(seed=e, states=states, obs=obs, actions=ep["actions"].astype(np.float32),
                                        rewards=ep["rewards"].astype(np.float32), successes=np.zeros(t, dtype=bool),
                                        images=resize_frames(ep["images"], size)))
    meta = {"task": spec.name, "expert": {"source": "imported CortexBench demonstrations",
                                          "file": imported.meta.get("source", ""),
                                          "sha256": imported.meta.get("source_sha256", ""),
                                          "image_shape": imported.meta.get("image_shape"),
                                          "resized_to": size}}
    return ImportedDemoSet(spec.name, episodes, meta)


def check_source(cfg) -> None:
    """UserError, before any work, when ``cfg``'s demonstrations cannot be had (a multi-task run: its
    members')."""
    if getattr(cfg.task, "members", None):
        import dataclasses

        for spec in cfg.task.member_specs():
            check_source(dataclasses.replace(cfg, task=spec))
        return
    source = cfg.profile.demo_source
    if source == "generated":
        from suites.demos import load_demos

        load_demos(cfg.task.name, cfg.profile.demos_for(cfg.task.suite))  # missing, unreadable or too few
        return
    if not type(cfg.encoder).uses_pixels:
        raise UserError(f"method {cfg.method.name!r} reads the simulator state, which imported CortexBench "
                        "episodes store in CortexBench's layout", "train pixel methods on imported demos")
    from suites.cortexbench import imported_episodes, imported_path

    if not imported_path(cfg.task.name).exists():
        raise UserError(f"no imported demonstrations for {cfg.task.name!r} at {str(imported_path(cfg.task.name))!r}",
                        f"import them with `bench demos import FILE --task {cfg.task.name}`, or drop --demos imported")
    imported_episodes(cfg.task.name)  # unreadable: refused before any work (the count check is imported_demoset's)


def run_demos(cfg) -> DemoSet:
    """The demonstrations a run trains on, from ``cfg.profile.demo_source``."""
    n = cfg.profile.demos_for(cfg.task.suite)
    if cfg.profile.demo_source == "generated":
        from suites.demos import load_demos

        return load_demos(cfg.task.name, n)
    check_source(cfg)
    return imported_demoset(cfg.task, n, cfg.profile.image_size)
