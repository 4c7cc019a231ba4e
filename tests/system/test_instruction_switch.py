"""A mid-episode instruction change on the shipped model (``models/mt10-state``), served by the
real binary, in a real Meta-World MT10 episode: the new ``PlanRequest.instruction`` makes the
server replan at that step with the new instruction's skill, the skill stays the new one at the
later replans, and the behaviour follows it.

The episode is pick-place-v3 (evaluation goal variation 0 of ``MT10(1000)``) under "pick a puck,
and place the puck to the goal" (code 7 in every evaluation replan) switched at step 10 to "reach
the goal point" (reach-v3's instruction, code 12). The same scene serves both tasks, so the
behaviours are easy to tell apart: kept on pick-place the arm grips the puck, lifts it and
succeeds; switched to reach it opens the gripper, leaves the puck on the table and takes the hand
to the goal alone. Step 10 is no scheduled replan (the model replans every 7 steps), so the replan
there is the instruction's doing. The control episodes use the same environment and noise seeds:
one keeps the instruction (same observations up to the switch), one keeps it but forces a replan
at step 10, so it replans at the same steps with the same noise as the switched episode and only
the instruction differs. ~3 s of episodes after the server is up.
"""

from __future__ import annotations

import json
import pathlib
from dataclasses import dataclass

import numpy as np
import pytest

from skilldiffuser_client import PolicyClient
from skilldiffuser_client.client import PlanResult
from skilldiffuser_client.envs.metaworld import MT10_INSTRUCTIONS, Mt10Env, cached_mt10

REPO = pathlib.Path(__file__).resolve().parents[2]
MODEL = REPO / "models" / "mt10-state"
RESULTS = REPO / "docs" / "results" / "mt10-state" / "results.json"
TASK = "pick-place-v3"  # the episode's task, under its own instruction until the switch
NEW_TASK = "reach-v3"  # whose instruction replaces it
INSTRUCTION_A = MT10_INSTRUCTIONS[TASK]
INSTRUCTION_B = MT10_INSTRUCTIONS[NEW_TASK]
VARIATION, SEED = 0, 0  # evaluation goal variation; environment and noise seed
SWITCH = 10  # not a multiple of replan_every (7)
STEPS = 60


@dataclass
class Rollout:
    """One episode's replies, observations (``STEPS + 1``) and per-step successes."""

    results: list[PlanResult]
    observations: np.ndarray
    successes: list[bool]

    def replans(self) -> list[tuple[int, int]]:
        """(step, skill) of the steps that made a new plan."""
        return [(r.step, r.skill) for r in self.results if r.replanned]

    def actions(self) -> np.ndarray:
        return np.stack([r.action for r in self.results])


@pytest.fixture(scope="module")
def shipped(binary, serve, tmp_path_factory):
    """The shipped MT10 state model, served by the real binary."""
    if not (MODEL / "model.safetensors").is_file():
        pytest.fail(f"no shipped model at {MODEL}")
    with serve(binary, MODEL, tmp_path_factory.mktemp("shipped")) as (address, _), \
            PolicyClient(address) as client:
        yield client


@pytest.fixture(scope="module")
def env():
    e = Mt10Env(TASK, cached_mt10(1000))
    yield e
    e.close()


def rollout(client: PolicyClient, env: Mt10Env, *, switch_to: str | None = None,
            force_at_switch: bool = False, stream: bool = False) -> Rollout:
    """``STEPS`` steps under ``INSTRUCTION_A``; at step ``SWITCH`` the Plan request carries
    ``switch_to`` (if given; the episode keeps it afterwards) and ``force_replan``."""
    obs, _ = env.reset(VARIATION, seed=SEED)
    results, observations, successes = [], [obs], []
    with client.episode(INSTRUCTION_A, seed=SEED, stream=stream) as ep:
        for t in range(STEPS):
            at_switch = t == SWITCH
            r = ep.plan(obs, instruction=switch_to if at_switch else None,
                        force_replan=force_at_switch and at_switch)
            step = env.step(r.action)
            obs = step.observation
            results.append(r)
            observations.append(obs)
            successes.append(step.success)
    return Rollout(results, np.stack(observations), successes)


def puck_lift(r: Rollout) -> float:
    """How far the puck rose (observation 4:7 is the puck's position)."""
    return float(r.observations[:, 6].max() - r.observations[0, 6])


def hand_to_puck(r: Rollout) -> float:
    return float(np.linalg.norm(r.observations[-1, :3] - r.observations[-1, 4:7]))


def hand_to_goal(r: Rollout) -> float:
    return float(np.linalg.norm(r.observations[-1, :3] - r.observations[-1, 36:39]))


def grip_after_switch(r: Rollout) -> float:
    """The mean gripper command from the switch on (+1 closes, -1 opens)."""
    return float(r.actions()[SWITCH:, 3].mean())


def test_instruction_switch_changes_skill_and_behaviour(shipped, env):
    info = shipped.info()
    assert info.num_skills == 20 and info.replan_every == 7 and SWITCH % info.replan_every != 0
    assert {INSTRUCTION_A, INSTRUCTION_B} <= set(info.training_instructions)
    per_task = json.loads(RESULTS.read_text())["skills"]["per_task"]
    code_a, code_b = per_task[TASK]["code"], per_task[NEW_TASK]["code"]
    assert (code_a, code_b) == (7, 12)  # different instruction groups (model card)

    control = rollout(shipped, env)  # instruction A throughout
    forced = rollout(shipped, env, force_at_switch=True)  # A throughout, replans where `switched` does
    switched = rollout(shipped, env, switch_to=INSTRUCTION_B)

    # Before the switch the episodes are the same, bit for bit: the divergence is the instruction's.
    for other in (forced, switched):
        np.testing.assert_array_equal(other.observations[:SWITCH + 1], control.observations[:SWITCH + 1])
        np.testing.assert_array_equal(other.actions()[:SWITCH], control.actions()[:SWITCH])

    # Under A every replan uses A's code; step 10 is mid-plan for the control.
    assert control.replans() == [(s, code_a) for s in range(0, STEPS, 7)]
    assert not control.results[SWITCH].replanned
    # The instruction change replans at once, with B's code, and B's code stays at every later
    # replan (every 7 steps from the switch), as A's stays in the forced control.
    after = range(SWITCH, STEPS, 7)
    assert switched.results[SWITCH].replanned and switched.results[SWITCH].skill == code_b != code_a
    assert switched.replans() == [(0, code_a), (7, code_a)] + [(s, code_b) for s in after]
    assert forced.replans() == [(0, code_a), (7, code_a)] + [(s, code_a) for s in after]
    assert all(r.skill == code_b for r in switched.results[SWITCH:])

    # Same replan steps and noise as the forced control, so what differs is the instruction: the
    # plan made at the switch, the actions from it on and the trajectory.
    latent_diff = np.abs(switched.results[SWITCH].planned_latents - forced.results[SWITCH].planned_latents)
    assert latent_diff.max() > 0.02, latent_diff.max()  # measured 0.041
    action_diff = np.abs(switched.actions()[SWITCH:] - forced.actions()[SWITCH:]).max(axis=1)
    assert action_diff[0] > 0.2, action_diff[0]  # measured 0.45 at the switch step
    assert action_diff.max() > 0.5, action_diff.max()  # measured 1.18

    # Kept on pick-place, the arm closes the gripper, lifts the puck and succeeds (measured: step
    # 42, lift 9 cm, gripper +0.73); told to reach, it opens the gripper, leaves the puck on the
    # table and takes the hand to the goal alone (gripper +0.22, lift 0, hand–puck 21 cm,
    # hand–goal 3 cm).
    for keep in (control, forced):
        assert any(keep.successes), "the control should succeed at pick-place"
        assert puck_lift(keep) > 0.04 and grip_after_switch(keep) > 0.5 and hand_to_puck(keep) < 0.06
    assert not any(switched.successes)
    assert puck_lift(switched) < 0.01, puck_lift(switched)
    assert grip_after_switch(switched) < 0.4, grip_after_switch(switched)
    assert hand_to_puck(switched) > 0.15, hand_to_puck(switched)
    assert hand_to_goal(switched) < 0.06, hand_to_goal(switched)


def test_instruction_switch_over_plan_stream(shipped, env):
    """The same switch over one ``PlanStream`` (the instruction rides on a later request of the
    stream): the same skills, plans and actions as the unary episode."""
    unary = rollout(shipped, env, switch_to=INSTRUCTION_B)
    streamed = rollout(shipped, env, switch_to=INSTRUCTION_B, stream=True)
    assert streamed.replans() == unary.replans()
    assert streamed.results[SWITCH].replanned and streamed.results[SWITCH].skill == 12
    np.testing.assert_array_equal(streamed.actions(), unary.actions())
    for s, u in zip(streamed.results, unary.results, strict=True):
        np.testing.assert_array_equal(s.planned_latents, u.planned_latents)
