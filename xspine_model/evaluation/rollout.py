"""Closed-loop rollouts in the simulator, and the reference policies.

One rollout of a planned trajectory: seeded view offsets and start (as
episode synthesis draws them), then per step: render the views at the
current pose exactly as episodes store them (``scenes.observe``: the
anatomy is cached, the cannula composited, the image quantised and
clipped as stored), query the policy every ``query_every`` steps for a
chunk, combine the chunks' predictions for this step
(``policies.ensemble.TemporalEnsembler``), apply the first aggregated action
(``motion.apply_action``), and tell the policy the action it executed
(``executed``, every policy has it: a robot knows what it commanded). It
stops after ``steps`` steps (eval's ``--max-steps``, 1.5 T by default: the
expert needs T - 1) or when the policy says it is done (``done``): the
landmark policy at its estimated depth, ACT when its own commands have
stood still (``[model] stop_mm``, ``stop_steps``), the reference policies
when their script is played out. Nothing else ends a rollout: the plan and
the true pose only grade it, so a policy that never stops runs to the
budget and is graded where it ends (past the target, if it kept going).
Options: lock translation and rotation once insertion starts (the study's
proposed safeguard); pose updates after insertion started are counted
either way.

Shots: at each query step the rollout asks the policy whether it wants a new
bi-plane acquisition (``wants_shot``; a policy without it takes one every
time, as every policy did before shots were counted). If it does, the views
are rendered and counted; if not, the policy gets an ``Observation`` whose
``images`` is None and acts on what it last saw and the commands it has
executed. With a shot budget (``shots``), a policy that asks for a shot once
the budget is spent ends its rollout where it stands (``out_of_shots``), and
is graded there. Every observation tells the policy how many shots the
budget still allows (``Observation.shots_left``), so that one may plan with
them (the landmark policy's check shots do).

A learned policy sees a ``policies.Observation`` only (images, projection
matrices, side): never the plan or the pose. The reference policies are
scripted from the plan, which ``script`` hands them before the rollout:

- ``ExpertPolicy``: replays the expert motion from the rollout's start
  (what episode synthesis records), so simulator and grader can be checked
  without learning;
- ``NoisyExpert(k)``: the expert aiming at a plan shifted sideways by k mm
  (a parallel path), so acceptance must fall as k grows.

Both follow a shot ``schedule``: ``every`` step (the baseline: the images a
learned policy needed before shots were counted), or ``phases``: one at the
start and one at the first step of each later phase of their script, what a
surgeon checks with before going on. Their motion never reads the images.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from xspine_data.config import EpisodeParams
from xspine_data.episode_scene import Target, expert_actions
from xspine_data.motion import (
    INSERTION,
    PHASES,
    apply_action,
)
from xspine_data.scenes import observe

from ..policies import Observation
from ..policies.ensemble import ACT_M, TemporalEnsembler, harden

SCHEDULES = ("every", "phases")


class ExpertPolicy:
    """The scripted expert (a reference, not a learned policy: it is given the plan)."""

    name = "expert"

    def __init__(self, horizon: int = 20, schedule: str = "every"):
        if schedule not in SCHEDULES:
            raise ValueError(f"Expected a shot schedule in {SCHEDULES}. Got {schedule!r} instead.")
        self.horizon, self.schedule = horizon, schedule
        self.actions: np.ndarray | None = None
        if schedule != "every":
            self.name = f"{self.name}@{schedule}"

    def script(self, start: np.ndarray, tgt: Target, ep: EpisodeParams, rng: np.random.Generator) -> None:
        self.actions = expert_actions(start, tgt, ep)

    def reset(self) -> None:
        self.moves = 0

    @property
    def wants_shot(self) -> bool:
        """Every step, or (``phases``) at the start and where the script's phase changes."""
        if self.schedule == "every" or self.moves == 0:
            return True
        a = self.actions
        t = min(self.moves, len(a) - 1)
        return bool(np.argmax(a[t, 7:10]) != np.argmax(a[t - 1, 7:10]))

    def executed(self, action: np.ndarray) -> None:
        self.moves += 1

    @property
    def done(self) -> bool:
        """The script played out: every move before its final stop executed."""
        return self.actions is not None and self.moves >= len(self.actions) - 1

    def chunk(self, obs: Observation) -> np.ndarray:
        t = obs.t
        out = np.repeat(self.actions[-1:], self.horizon, axis=0)  # past the end: the stop
        part = self.actions[t : t + self.horizon]
        out[: len(part)] = part
        return out


class NoisyExpert(ExpertPolicy):
    """The expert aiming at the plan moved ``offset_mm`` sideways (random direction across the axis)."""

    def __init__(self, offset_mm: float, horizon: int = 20, schedule: str = "every"):
        super().__init__(horizon, schedule)
        self.offset_mm = float(offset_mm)
        self.name = f"noisy-expert:{offset_mm:g}" + ("" if schedule == "every" else f"@{schedule}")

    def script(self, start: np.ndarray, tgt: Target, ep: EpisodeParams, rng: np.random.Generator) -> None:
        a = tgt.axis
        u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(a, u)
        phi = rng.uniform(0, 2 * np.pi)
        shift = self.offset_mm * (np.cos(phi) * u + np.sin(phi) * v)
        self.actions = expert_actions(start, replace(tgt, entry=tgt.entry + shift, target=tgt.target + shift), ep)


def policy_m(policy) -> float:
    """The ensembler weight ``policy``'s rollouts use when not told another: its own ``ensemble_m``
    (an ACT's ``[model] ensemble_m``), else ACT's ``ACT_M``."""
    return float(getattr(policy, "ensemble_m", ACT_M))


@dataclass
class RolloutResult:
    final_pose: np.ndarray
    poses: np.ndarray
    steps: int
    post_insertion_updates: int
    reached_depth: bool  # the tip reached the planned depth at some step (measured, never a stop)
    phase: str = PHASES[0]  # the furthest phase the executed actions reached
    shots: int = 0  # bi-plane acquisitions the policy received (each renders its views once)
    out_of_shots: bool = False  # it asked for a shot past its budget, which ended it
    shot_steps: tuple = ()  # the step of each shot taken (poses[t] is the pose it was taken at)


def rollout(
    scene,
    views: tuple[str, ...],
    policy,
    start: np.ndarray,
    tgt: Target | None,
    steps: int,
    query_every: int = 1,
    m: float | None = None,
    lock_insertion: bool = False,
    tol: float = 1e-6,
    noise: np.random.Generator | None = None,
    side: str | None = None,
    level: str | None = None,
    shots: int | None = None,
) -> RolloutResult:
    """Run ``policy`` from ``start`` for at most ``steps`` steps (see the module docstring);
    ``noise`` draws the quantum noise when the scene has photons (as episodes were rendered).
    ``tgt`` (the plan) only measures whether the insertion reached the planned depth: it never
    reaches the policy and never ends the rollout. Without a plan (``tgt`` None, real X-rays
    with no registered CT) ``side`` names the side. ``level``: the treated vertebra, which the
    policy is told as it is told the side (``Observation.level``). ``m``: the ensembler's weight
    (``policies.ensemble``); None takes the policy's own (``ensemble_m``: ACT's ``[model]
    ensemble_m``), else ACT's 0.01. ``shots``: the shot budget (None: unlimited)."""
    m = policy_m(policy) if m is None else m
    side = 0 if (tgt.side if tgt is not None else side) == "left" else 1
    told = getattr(policy, "executed", None)
    policy.reset()
    ens = TemporalEnsembler(policy.horizon, m)
    projections = np.stack([scene.cameras[v].P for v in views]) if scene is not None else None
    pose, poses = start.copy(), [start.copy()]
    inserting, updates, reached, furthest = False, 0, False, 0
    length = float(np.linalg.norm(tgt.target - tgt.entry)) if tgt is not None else np.inf
    taken = 0
    shot_steps: list[int] = []
    out_of_shots = False
    for t in range(steps):
        if t % query_every == 0:
            images = None
            if getattr(policy, "wants_shot", True):
                if shots is not None and len(shot_steps) >= shots:
                    out_of_shots = True
                    break
                images = observe(scene, pose, views, noise)
                shot_steps.append(t)
            left = None if shots is None else shots - len(shot_steps)
            ens.add(policy.chunk(Observation(t, images, projections, tuple(views), side, level, left)))
        if getattr(policy, "done", False):
            break
        a = harden(ens.pop(), side)
        furthest = max(furthest, int(np.argmax(a[7:10])))
        if a[7 + INSERTION] == 1.0:
            inserting = True
        if inserting:
            if np.abs(a[0:6]).max() > tol:
                updates += 1
            if lock_insertion:
                a[0:6] = 0.0
        if told is not None:
            told(a)
        pose = apply_action(pose, a)
        poses.append(pose.copy())
        taken = t + 1
        if tgt is not None and inserting and (pose[:3, 3] - tgt.entry) @ tgt.axis >= length - 1e-6:
            reached = True
    phase, n = PHASES[furthest], len(shot_steps)
    return RolloutResult(pose, np.stack(poses), taken, updates, reached, phase, n, out_of_shots, tuple(shot_steps))
