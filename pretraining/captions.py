"""Captions grounded in the simulator state: one template per suite, read from the state at each frame.

Each corpus frame gets three texts: the task's Text-Simple name, its Table G caption, and a short phrase
built here from the simulator (gripper open or closed, drawer open fraction, walker upright or fallen, ...),
so that words carry meaning the images can confirm, as TADP's captions from a captioning model do.
The thresholds are coarse buckets chosen by eye on the experts' rollouts; they only need to be consistent.
"""
from __future__ import annotations

import numpy as np


def _bucket(x: float, edges: tuple[float, ...], words: tuple[str, ...]) -> str:
    for edge, word in zip(edges, words):
        if x < edge:
            return word
    return words[-1]


def dmc_phrase(task: str, physics) -> str:
    if task.startswith("walker"):
        upright = float(physics.torso_upright())
        height = float(physics.torso_height())
        speed = float(physics.horizontal_velocity())
        pose = _bucket(upright, (0.0, 0.7), ("the walker is upside down", "the walker is leaning over",
                                             "the walker is upright"))
        level = _bucket(height, (0.5, 1.0), ("lying on the floor", "crouching low", "standing tall"))
        move = _bucket(speed, (-0.5, 0.5, 2.0), ("moving backward", "standing still", "walking forward",
                                                 "running forward"))
        return f"{pose}, {level}, {move}"
    if task.startswith("cheetah"):
        speed = float(physics.speed())
        zz = float(physics.named.data.xmat["torso"][8])
        pose = "the cheetah is upright" if zz > 0.5 else "the cheetah is flipped over"
        move = _bucket(speed, (-0.5, 0.5, 4.0), ("moving backward", "standing still", "moving forward slowly",
                                                 "running fast"))
        return f"{pose}, {move}"
    if task.startswith("reacher"):
        d = float(physics.finger_to_target_dist())
        where = _bucket(d, (0.03, 0.08, 0.18), ("the fingertip touches the red target", "the fingertip is near the target",
                                                "the arm points toward the target", "the arm is far from the target"))
        tx, ty = (float(v) for v in physics.named.model.geom_pos["target", :2])
        side = ("left" if tx < 0 else "right") + (" top" if ty > 0 else " bottom")
        return f"{where}, target at the {side}"
    if task.startswith("finger"):
        w = abs(float(physics.hinge_velocity()))
        spin = _bucket(w, (0.5, 5.0), ("the spinner is still", "the spinner turns slowly", "the spinner spins fast"))
        return spin
    return ""


class MetaWorldPhrases:
    """MetaWorld's goal-observable state: hand xyz [0:3], gripper opening [3], object xyz [4:7], goal [-3:]."""

    def __init__(self, task: str, first_obs: np.ndarray):
        self.task = task
        self.obj0 = np.asarray(first_obs[4:7], dtype=np.float64).copy()

    def __call__(self, obs: np.ndarray) -> str:
        hand, grip, obj, goal = obs[0:3], float(obs[3]), obs[4:7], obs[-3:]
        parts = ["the gripper is open" if grip > 0.6 else "the gripper is closed"]
        near = float(np.linalg.norm(hand - obj))
        parts.append(_bucket(near, (0.04, 0.12), ("the hand holds the object", "the hand is near the object",
                                                  "the hand is away from the object")))
        if self.task == "drawer-open":
            frac = float(np.clip((self.obj0[1] - obj[1]) / 0.15, 0.0, 1.0))
            parts.append(_bucket(frac, (0.15, 0.7), ("the drawer is closed", "the drawer is half open",
                                                     "the drawer is open")))
        elif self.task == "button-press-topdown":
            pressed = float(self.obj0[2] - obj[2])
            parts.append("the button is pressed" if pressed > 0.02 else "the button is not pressed")
        else:
            lifted = float(obj[2] - self.obj0[2])
            parts.append("the object is lifted" if lifted > 0.03 else "the object rests on the table")
            d = float(np.linalg.norm(obj - goal))
            parts.append(_bucket(d, (0.05, 0.15), ("the object is at the goal", "the object is close to the goal",
                                                   "the object is far from the goal")))
        return ", ".join(parts)


def adroit_phrase(task: str, obs: np.ndarray) -> str:
    if task == "pen":
        obj_pos, orien, desired = obs[24:27], obs[33:36], obs[36:39]
        cos = float(np.dot(orien, desired) / (np.linalg.norm(orien) * np.linalg.norm(desired) + 1e-8))
        align = _bucket(cos, (0.5, 0.9), ("the pen points away from the goal", "the pen is turning toward the goal",
                                          "the pen matches the goal orientation"))
        held = "the pen has dropped" if obj_pos[2] < 0.075 else "the pen is held in the hand"
        return f"{align}, {held}"
    if task == "relocate":
        palm_obj, obj_target = obs[30:33], obs[36:39]
        reach = _bucket(float(np.linalg.norm(palm_obj)), (0.06, 0.2), ("the hand grasps the ball",
                                                                        "the hand is near the ball",
                                                                        "the hand is far from the ball"))
        goal = _bucket(float(np.linalg.norm(obj_target)), (0.07, 0.25), ("the ball is at the target",
                                                                         "the ball is close to the target",
                                                                         "the ball is far from the target"))
        return f"{reach}, {goal}"
    return ""
