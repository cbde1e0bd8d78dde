"""The swarm decision compiled ahead of time (``torch.export`` + AOTInductor): write a package.

:func:`~torchrl_ctfde.deploy.load_decision` (what ``SwarmRuntime(..., decision=path)`` runs) loads one.
"""
from __future__ import annotations

import os

import torch

from torchrl_ctfde.deploy.runtime import SwarmRuntime, example_swarm, pad_hazards

__all__ = ["compile_decision"]


class _Decide(torch.nn.Module):
    def __init__(self, runtime: SwarmRuntime):
        super().__init__()
        self.runtime = runtime
        self.actor = runtime.actor if isinstance(runtime.actor, torch.nn.Module) else None

    def forward(self, position, velocity, start, goal, hazard_position, hazard_mask, parked, path_length=None):
        rt = self.runtime
        return rt._decide(rt.scenario, position, velocity, start, goal, hazard_position, hazard_mask, parked,
                          path_length=path_length)


def compile_decision(policy: str | os.PathLike, path: str | os.PathLike, *, local: bool | None = None,
                     max_uavs: int = 4096, max_hazards: int = 1024) -> str:
    """Compiles a policy file's whole decision ahead of time (AOTInductor) for this machine.

    The decision of :meth:`SwarmRuntime.act` (observation, mean field or neighbour set, actor,
    IFDS step) for a swarm ``[n, 3]`` with ``2 <= n <= max_uavs`` among up to ``max_hazards``
    hazards of the trained radius is exported with dynamic sizes (the neighbour-set layout's path
    lengths are one more input) and compiled to native code, about a minute once; the package
    loads with torch alone (``SwarmRuntime.load(policy, decision=path)``). It is built for the CPU
    it was compiled on: compile it on the ground station.

    Args:
        policy: a file of :func:`~torchrl_ctfde.deploy.export_policy`.
        path: where to write the package (``.pt2``).
        local: as in :class:`SwarmRuntime` (default: the policy's mode); baked in.
        max_uavs, max_hazards: the largest sizes the package accepts.

    Returns:
        the path written.

    Examples:
        >>> from torchrl_ctfde.deploy import SwarmRuntime, compile_decision
        >>> compile_decision("policy.pt2", "decision.pt2")  # doctest: +SKIP
        'decision.pt2'
        >>> runtime = SwarmRuntime.load("policy.pt2", decision="decision.pt2")  # doctest: +SKIP
    """
    rt = SwarmRuntime.load(policy, local=local)
    n = torch.export.Dim("n_uavs", min=2, max=max_uavs)
    # hazard slots are padded past the observed ones (shorter sets take another code path)
    k = torch.export.Dim("n_hazards", min=rt.n_slots + 1, max=max(max_hazards, rt.n_slots + 2))
    hz, hm = pad_hazards(torch.tensor([[0.0, 0.6, 2.2]]), torch.ones(1, dtype=torch.bool), rt.n_slots + 2)
    # distinct tensors: an input passed twice would be traced as one (start "is" position)
    example = (*example_swarm(6, 0.1), hz, hm, torch.zeros(6, dtype=torch.bool))
    shapes = ({0: n}, {0: n}, {0: n}, {0: n}, {0: k}, {0: k}, {0: n})
    if rt.neighbour_set is not None:
        example, shapes = (*example, torch.linspace(0.0, 5.0, 6)), (*shapes, {0: n})
    from torch import _inductor

    with torch.no_grad():
        program = torch.export.export(_Decide(rt), example, dynamic_shapes=shapes, strict=False)
        return _inductor.aoti_compile_and_package(program, package_path=os.fspath(path))
