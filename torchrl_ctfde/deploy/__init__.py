"""Deployment of trained policies: per-UAV and swarm runtimes, policy export, ground-station loop."""
from torchrl_ctfde.deploy.export import (
    FORMAT_VERSION,
    ExportedPolicy,
    build_actor,
    export_policy,
    load_exported_policy,
    make_checkpoint,
    policy_config,
)
from torchrl_ctfde.deploy.runtime import Decision, SwarmRuntime, UAVRuntime, load_decision
from torchrl_ctfde.deploy.aot import compile_decision

__all__ = [
    "FORMAT_VERSION",
    "Decision",
    "ExportedPolicy",
    "SwarmRuntime",
    "UAVRuntime",
    "build_actor",
    "compile_decision",
    "export_policy",
    "load_decision",
    "load_exported_policy",
    "make_checkpoint",
    "policy_config",
]
