"""What drives a car in highway-env: policies, the tracking controller and the plan check.

    from motionlm.agent import load_policy, reset_policy
    policy = load_policy("runs/ft", num_rollouts=16, plan_choice="mode")  # or "expert", ...
    reset_policy(policy, env, seed, recorder)   # share the caller's SceneRecorder
    acc, steer = policy.act(env)

Modules: `policy` (the Policy protocol; expert, perturbed-expert, constant-velocity,
expert-plan, model and exported-model policies; `load_policy`; the nucleus-mass defaults),
`controller` (tracking a plan with the inverse of highway-env's kinematic bicycle; numpy only),
`plan_check` (the collision / road check of the `checked` plan choice). Nothing here imports
`motionlm.train` or `motionlm.eval`; torch and highway-env are imported only when a policy
that needs them is built or reset.
"""

from __future__ import annotations

from motionlm.agent.controller import ControllerConfig, VehicleState, interpolate_plan, track
from motionlm.agent.plan_check import CheckConfig
from motionlm.agent.policy import (
    BUILTIN_POLICIES,
    CLOSED_LOOP_TOP_P,
    DAGGER_ROLLOUT_TOP_P,
    OPEN_LOOP_TOP_P,
    PLAN_CHOICES,
    PLAN_STARTS,
    ConstantVelocityPolicy,
    ExpertPlanPolicy,
    ExpertPolicy,
    ExportedPolicy,
    ModelPolicy,
    PerturbedExpertPolicy,
    Policy,
    PolicyError,
    load_policy,
    policy_kind,
    reset_policy,
)

__all__ = [
    "BUILTIN_POLICIES",
    "CLOSED_LOOP_TOP_P",
    "DAGGER_ROLLOUT_TOP_P",
    "OPEN_LOOP_TOP_P",
    "PLAN_CHOICES",
    "PLAN_STARTS",
    "CheckConfig",
    "ConstantVelocityPolicy",
    "ControllerConfig",
    "ExpertPlanPolicy",
    "ExpertPolicy",
    "ExportedPolicy",
    "ModelPolicy",
    "PerturbedExpertPolicy",
    "Policy",
    "PolicyError",
    "VehicleState",
    "interpolate_plan",
    "load_policy",
    "policy_kind",
    "reset_policy",
    "track",
]
