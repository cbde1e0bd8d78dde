"""The swarm decision compiled ahead of time (``torch.export`` + AOTInductor): write and load a package."""
from __future__ import annotations

import os
from typing import Callable

import torch

from torchrl_ctfde.deploy.runtime import Decision, SwarmRuntime

__all__ = ["compile_decision", "load_decision"]


def _pad_hazards(position: torch.Tensor, mask: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Pads the hazard slots to at least ``k`` with empty (masked) ones."""
    missing = k - position.shape[-2]
    if missing <= 0:
        return position, mask
    return (torch.cat([position, position.new_zeros(missing, 3)]),
            torch.cat([mask, mask.new_zeros(missing)]))


def _example_swarm(n: int, speed: float) -> tuple[torch.Tensor, ...]:
    """``(position, velocity, start, goal)`` of ``n`` UAVs on a line, as distinct tensors."""
    x = torch.linspace(-1.0, 1.0, n)
    p = torch.stack([x, 0.5 * x, torch.full_like(x, 2.0)], -1)
    return p, torch.full_like(p, speed), p - 1.0, p + 3.0


class _Decide(torch.nn.Module):
    def __init__(self, runtime: SwarmRuntime):
        super().__init__()
        self.runtime = runtime
        self.actor = runtime.actor if isinstance(runtime.actor, torch.nn.Module) else None

    def forward(self, position, velocity, start, goal, hazard_position, hazard_mask, parked):
        rt = self.runtime
        return rt._decide(rt.scenario, position, velocity, start, goal, hazard_position, hazard_mask, parked)


def compile_decision(policy: str | os.PathLike, path: str | os.PathLike, *, local: bool | None = None,
                     max_uavs: int = 4096, max_hazards: int = 1024) -> str:
    """Compiles a policy file's whole decision ahead of time (AOTInductor) for this machine.

    The decision of :meth:`SwarmRuntime.act` (observation, mean field, actor, IFDS step) for a
    swarm ``[n, 3]`` with ``2 <= n <= max_uavs`` among up to ``max_hazards`` hazards of the trained
    radius is exported with dynamic sizes and compiled to native code, about a minute once; the
    package loads with torch alone (``SwarmRuntime.load(policy, decision=path)``). It is built for
    the CPU it was compiled on: compile it on the ground station.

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
    hz, hm = _pad_hazards(torch.tensor([[0.0, 0.6, 2.2]]), torch.ones(1, dtype=torch.bool), rt.n_slots + 2)
    # distinct tensors: an input passed twice would be traced as one (start "is" position)
    example = (*_example_swarm(6, 0.1), hz, hm, torch.zeros(6, dtype=torch.bool))
    shapes = ({0: n}, {0: n}, {0: n}, {0: n}, {0: k}, {0: k}, {0: n})
    from torch import _inductor

    with torch.no_grad():
        program = torch.export.export(_Decide(rt), example, dynamic_shapes=shapes, strict=False)
        return _inductor.aoti_compile_and_package(program, package_path=os.fspath(path))


def load_decision(path: str | os.PathLike, runtime: SwarmRuntime) -> Callable[..., Decision]:
    """The package of :func:`compile_decision` at ``path`` as ``runtime``'s decision of one swarm.

    The callable takes ``(position, velocity, start, goal, hazard_position, hazard_mask, parked)``
    of 2 or more UAVs among hazards of the trained radius and returns a :class:`Decision`;
    ``SwarmRuntime(..., decision=path)`` loads it. A package compiled for another policy,
    scenario or mode (commands differing from ``runtime``'s on a test swarm) raises ``ValueError``.

    Examples:
        >>> from torchrl_ctfde.deploy import SwarmRuntime, load_decision
        >>> decide = load_decision("decision.pt2", SwarmRuntime.load("policy.pt2"))  # doctest: +SKIP
    """
    from torch import _inductor

    package = _inductor.aoti_load_package(os.fspath(path))

    def decide(position, velocity, start, goal, hazard_position, hazard_mask, parked) -> Decision:
        hazard_position, hazard_mask = _pad_hazards(hazard_position, hazard_mask, runtime.n_slots + 1)
        return Decision(*package(position, velocity, start, goal, hazard_position, hazard_mask, parked))

    swarm, hz = _example_swarm(5, 0.2), torch.tensor([[0.0, 0.6, 2.2], [1.0, -0.5, 1.8]])
    parked = torch.zeros(5, dtype=torch.bool)
    ref = runtime.act(*swarm, hz, parked=parked).command
    got = decide(*swarm, hz, torch.ones(2, dtype=torch.bool), parked).command
    if not torch.allclose(got, ref, atol=1e-4):
        raise ValueError(
            f"decision file {os.fspath(path)!r} does not match this policy (compiled for another policy, "
            f"scenario or mode?): commands differ by {float((got - ref).abs().max()):.3g}."
        )
    return decide
