"""bench expert train --task T | list: the RL experts whose deterministic actors can make DMC demos.

``train`` runs soft actor-critic on the true state of the task (suites/sac.py) with the settings the task's
``expert`` dict names, seeded and single-threaded; it checkpoints every 5 episodes under
``.cache/orca-bench/experts/<task>/`` and resumes there after a kill, then writes
``weights/experts/<task>/actor.safetensors`` and ``card.json`` (settings, learning curve, returns of the
deterministic actor from 5 held-out starts, checksum, git commit).  Regenerate the task's demos afterwards:
``bench demos --task T --force``.
"""
from __future__ import annotations

import time

from bench.commands._lists import name_list


def add_parser(sub):
    p = sub.add_parser("expert", help="train the RL experts (SAC on the true state) that can make DMC's demos",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("action", choices=["train", "list"], help="train a task's expert, or list them")
    p.add_argument("--task", action="append", default=None, help="task name (repeatable or comma-separated)")
    p.add_argument("--force", action="store_true", help="discard the checkpoint and the weights and train anew")
    return p


def _sac_tasks():
    from bench.registry import TASKS

    return [s for s in TASKS if s.expert.get("kind") == "sac"]


def run(args) -> int:
    import shutil

    from bench.cache import cache_root
    from bench.errors import UserError
    from bench.registry import TASKS
    from pretraining.weights import CARD
    from suites.sac import expert_dir, train_sac, training_settings, write_expert

    sac = _sac_tasks()
    names = name_list(args.task, "--task", "task", "walker-stand", "every task with an RL expert") or []
    specs = [TASKS.get(n) for n in names]  # an unknown name is refused here, before any work
    if args.action == "list":
        if args.force:
            raise UserError("--force applies to `bench expert train`", "drop --force to list the experts")
        if specs:  # the asked-for tasks, with what makes their demos when it is not an RL expert
            for s in specs:
                if s.expert.get("kind") == "sac":
                    state = "trained" if (expert_dir(s.name) / CARD).is_file() else "missing"
                    print(f"{s.name:14s} {state}  {training_settings(s.expert)}")
                else:
                    print(f"{s.name:14s} no RL expert: its demos come from {s.expert.get('kind', 'its expert')}")
            return 0
        if not sac:
            print("no task names an RL expert: every DMC task's demos come from MPPI (measured better for "
                  "behaviour cloning at the small budget, README); `sac={...}` in a task's entry of "
                  "suites/dmc.py switches it")
        for s in sac:
            state = "trained" if (expert_dir(s.name) / CARD).is_file() else "missing"
            print(f"{s.name:14s} {state}  {training_settings(s.expert)}")
        return 0
    if not names:
        raise UserError("bench expert train needs --task",
                        f"one of {', '.join(s.name for s in sac)}" if sac else
                        "no task has an RL expert yet: give one SAC settings first (`sac={\"steps\": 100_000}` in its "
                        "entry of suites/dmc.py), then --task NAME")
    wrong = [s.name for s in specs if s.expert.get("kind") != "sac"]
    if wrong:
        raise UserError(f"tasks {wrong} have no RL expert (their expert is a planner or a scripted policy)",
                        f"one of {[s.name for s in sac]}" if sac else
                        "give the task SAC settings first (`sac={\"steps\": 100_000}` in its entry of suites/dmc.py)")
    for spec in specs:
        settings = training_settings(spec.expert)
        work = cache_root() / "experts" / spec.name
        if args.force:
            shutil.rmtree(work, ignore_errors=True)
        t0 = time.time()
        actor, history = train_sac(spec, settings, work, log=lambda m: print(m, flush=True))
        card = write_expert(spec, actor, history, settings, time.time() - t0)
        print(f"expert {spec.name}: deterministic returns {card['eval_returns']} -> {expert_dir(spec.name)}; "
              f"now `bench demos --task {spec.name} --force`", flush=True)
    return 0
