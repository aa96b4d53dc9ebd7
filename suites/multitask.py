"""Multi-task entries: one shared policy trained on the union of several tasks' demonstrations.

A ``MultiTaskSpec`` names its member tasks and carries what they share (suite, camera, horizon,
proprioception, metric), so a run's protocol, profile entries and record path work as for one task.  It has
no simulator of its own: a multi-task run (bench/multitask.py) renders, trains and evaluates through the
members.  Entries are registered *unlisted* (``bench.registry.Registry.register``): ``bench run --task``,
sweeps and tables find them by name, while listings of simulator tasks (``bench demos``, ``--suite``, the
suite contract tests) do not see them.

Registered: ``libero-long-multitask``, the paper's Table B multi-task column (KITCHEN-3, LIVING-1, STUDY-1
"jointly" trained "with a shared policy").
"""
from __future__ import annotations

from dataclasses import dataclass

from bench.errors import UserError
from bench.registry import TASKS
from suites.base import TaskSpec

#: Fields every member must agree on: the run's protocol states them once.
SHARED_FIELDS = ("horizon", "camera", "orientation", "proprio_dim", "metric", "success_min_steps")


@dataclass(frozen=True)
class MultiTaskSpec(TaskSpec):
    #: Registered member task names, in the order the record lists them.
    members: tuple[str, ...] = ()
    #: The members' suite (its profile entries apply: demos per task, evaluation episodes per task).
    member_suite: str = ""

    @property
    def suite(self) -> str:  # TaskSpec's class-level suite, per instance here
        return self.member_suite

    def member_specs(self) -> list[TaskSpec]:
        return [TASKS.get(m) for m in self.members]

    def make_env(self):
        raise UserError(f"{self.name!r} is a multi-task entry with no simulator of its own",
                        f"make the env of one of its tasks: {', '.join(self.members)}")

    @classmethod
    def of(cls, name: str, members: tuple[str, ...]) -> "MultiTaskSpec":
        """The entry over registered ``members``, their shared fields checked and copied."""
        specs = [TASKS.get(m) for m in members]
        if len(specs) < 2:
            raise ValueError(f"{name}: a multi-task entry needs two or more tasks, got {members}")
        shared = {}
        for f in ("suite", *SHARED_FIELDS):
            values = {getattr(s, f) for s in specs}
            if len(values) != 1:
                raise ValueError(f"{name}: members disagree on {f}: {sorted(map(str, values))}")
            shared[f] = values.pop()
        suite = shared.pop("suite")
        return cls(name=name, members=tuple(members), member_suite=suite, **shared,
                   prompt_name="; ".join(s.prompt_name for s in specs), caption="; ".join(s.caption for s in specs))


def _register() -> None:
    import suites.libero  # noqa: F401 - registers the member tasks

    TASKS.register(MultiTaskSpec.of("libero-long-multitask",
                                    ("libero-kitchen-3", "libero-living-1", "libero-study-1")), listed=False)


_register()
