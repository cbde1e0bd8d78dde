"""Checkpoint format and export of a trained actor to a self-contained ``torch.export`` file.

Checkpoint (what training saves, what :func:`export_policy` reads): a dict, or a file written by
``torch.save`` holding one::

    {
        "actor": actor.state_dict(),               # of make_actor(observation_dim, num_cells=...)
        "config": {
            "observation_dim": 52,                 # the actor's input size (mean-field-extended in CTFDE)
            "num_cells": [256, 256],               # hidden widths given to make_actor
            "mean_field": {"radius": 2.0, ...} or None,   # MeanFieldTransform keyword arguments
            "scenario": dataclasses.asdict(ScenarioConfig(...)),   # tangent frame, observation layout
                                                   # included (absent: policy_spec.LEGACY_SCENARIO)
            "n_observed_hazards": 5,               # optional: inferred from observation_dim
            "mode": "ctfde",                       # optional: "ctfde" (default) or "ctpde"
            "neighbours": 0,                       # optional: k >= 1 for the neighbour-set layout
        },
    }

``mean_field`` holds the keyword arguments of :class:`~torchrl_ctfde.transforms.MeanFieldTransform`
the policy was trained with (``radius``, ``weighting``, ``eps``, ``count_feature``,
``normalize_count``; the transform's own defaults fill the rest); ``None`` means the actor reads
the plain observation ``z^i`` (CTPDE, or CTFDE without mean field).

The exported file is a ``torch.export`` program (``.pt2``) of the actor, ``[n, observation_dim]``
observations to ``[n, 3]`` actions with ``n`` dynamic, plus the config as the extra file
``ctfde_policy.json``. For the neighbour-set layout (``neighbours = k``) the program takes
``(observation [n, observation_dim], neighbour_set [n, k, 7], path_share [n, 1])``, what
:meth:`SwarmRuntime.observe_neighbours <torchrl_ctfde.deploy.SwarmRuntime.observe_neighbours>`
builds. Loading it needs torch only (:func:`load_exported_policy`).
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import torch
from torch import nn

from torchrl_ctfde.modules.actor_critic import unshielded
from torchrl_ctfde.policy_spec import PolicySpec

__all__ = [
    "FORMAT_VERSION",
    "ExportedPolicy",
    "build_actor",
    "export_policy",
    "load_exported_policy",
    "make_checkpoint",
    "policy_config",
]

#: Version of the ``ctfde_policy.json`` metadata written by :func:`export_policy`.
FORMAT_VERSION = 1
_META_FILE = "ctfde_policy.json"
_MAX_UAVS = 1 << 16
_SET_FEATURES = 7  # a neighbour slot of 3-D UAVs: relative position, relative velocity, presence


class ExportedPolicy(NamedTuple):
    """A loaded policy file: the actor (``[n, observation_dim] -> [n, 3]``, with the neighbour set
    and path share for that layout) and its config."""

    actor: nn.Module
    config: dict


def policy_config(config: Mapping[str, Any]) -> dict:
    """Checks a checkpoint's ``"config"`` and returns it completed: :class:`~torchrl_ctfde.policy_spec.PolicySpec`'s dict form.

    Args:
        config: the ``"config"`` entry of a checkpoint (see the module docstring), today's form or
            an older one (:meth:`PolicySpec.from_config <torchrl_ctfde.policy_spec.PolicySpec.from_config>`).

    Returns:
        a JSON-serialisable dict with every field filled in (:meth:`PolicySpec.to_config`).

    Raises:
        ValueError: a missing or inconsistent field, named in the message.

    Examples:
        >>> from torchrl_ctfde.deploy import policy_config
        >>> cfg = policy_config({"observation_dim": 57, "num_cells": [64],
        ...                      "mean_field": {"radius": 2.0}, "scenario": {}})
        >>> cfg["n_observed_hazards"], cfg["mode"]
        (4, 'ctfde')
    """
    return PolicySpec.from_config(config).to_config()


def make_checkpoint(actor: nn.Module, **config) -> dict:
    """Builds the checkpoint dict :func:`export_policy` reads, from an actor and its config fields.

    Args:
        actor: the actor of :func:`~torchrl_ctfde.modules.actor_critic.make_actor`.
        **config: the fields of ``checkpoint["config"]`` (checked by :func:`policy_config`).

    Examples:
        >>> from torchrl_ctfde.deploy import make_checkpoint
        >>> from torchrl_ctfde.modules.actor_critic import make_actor
        >>> ckpt = make_checkpoint(make_actor(32, num_cells=[16]), observation_dim=32, num_cells=[16],
        ...                        mean_field=None, scenario={})
        >>> sorted(ckpt), ckpt["config"]["n_observed_hazards"]
        (['actor', 'config'], 5)
    """
    return {"actor": {k: v.detach().clone() for k, v in actor.state_dict().items()}, "config": policy_config(config)}


class _ActorOnTensors(nn.Module):
    """The checkpoint's TensorDict actor as a tensors-in, tensor-out module (what gets exported):
    one tensor per in-key of its network, in order."""

    def __init__(self, actor: nn.Module, in_keys, action_key):
        super().__init__()
        self.actor = actor
        self.in_keys, self.action_key = list(in_keys), action_key

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        from tensordict import TensorDict

        td = TensorDict(batch_size=inputs[0].shape[:1])
        for key, x in zip(self.in_keys, inputs):
            td.set(key, x)
        return self.actor(td).get(self.action_key)


def build_actor(checkpoint) -> tuple[nn.Module, dict]:
    """The checkpoint's actor (a ``TensorDictSequential``) with its weights loaded, and its config.

    The actor is :meth:`PolicySpec.load_actor <torchrl_ctfde.policy_spec.PolicySpec.load_actor>` of
    the checkpoint's config, so a residual actor (``action_center``) gets its residual head, a
    neighbour-set policy its set actor, and weights of another observation layout are refused.
    """
    if isinstance(checkpoint, (str, os.PathLike)):
        checkpoint = torch.load(checkpoint, map_location="cpu", weights_only=True)
    if not isinstance(checkpoint, Mapping):
        raise ValueError(f"checkpoint must be a dict or a file holding one, got {type(checkpoint).__name__}.")
    for key in ("actor", "config"):
        if key not in checkpoint:
            raise ValueError(f"checkpoint is missing {key!r} (has {sorted(checkpoint)}).")
    spec = PolicySpec.from_config(checkpoint["config"])
    return spec.load_actor(checkpoint["actor"], source="checkpoint['actor']"), spec.to_config()


def export_policy(checkpoint, path: str | os.PathLike) -> Path:
    """Exports a checkpoint's actor and config to one ``torch.export`` file.

    Args:
        checkpoint: a checkpoint dict (module docstring) or the path of a ``torch.save`` of one.
        path: where to write the ``.pt2`` file.

    Returns:
        the path written.

    Raises:
        ValueError: a malformed checkpoint, with the field named.

    Examples:
        >>> import tempfile, torch
        >>> from torchrl_ctfde.deploy import export_policy, load_exported_policy, make_checkpoint
        >>> from torchrl_ctfde.modules.actor_critic import make_actor
        >>> actor = make_actor(16, num_cells=[8])
        >>> ckpt = make_checkpoint(actor, observation_dim=16, num_cells=[8], mean_field=None, scenario={})
        >>> path = export_policy(ckpt, tempfile.mkdtemp() + "/policy.pt2")
        >>> policy = load_exported_policy(path)
        >>> policy.actor(torch.zeros(5, 16)).shape, policy.config["n_observed_hazards"]
        (torch.Size([5, 3]), 1)
    """
    actor, config = build_actor(checkpoint)
    # a shield reads positions: the runtime applies it (SwarmRuntime.shield), the file holds the rest
    wrapped = _ActorOnTensors(unshielded(actor), actor[0].in_keys, actor.out_keys[-1]).eval()
    example = (torch.zeros(2, config["observation_dim"]),)
    if config["neighbours"]:
        example += (torch.zeros(2, config["neighbours"], _SET_FEATURES), torch.zeros(2, 1))
    n = torch.export.Dim("n_uavs", min=1, max=_MAX_UAVS)
    with torch.no_grad():
        # one dynamic-shape spec per tensor of forward's *inputs
        program = torch.export.export(wrapped, example, dynamic_shapes=(tuple({0: n} for _ in example),),
                                      strict=False)
    meta = {"format_version": FORMAT_VERSION, "torch": torch.__version__, **config}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.export.save(program, path, extra_files={_META_FILE: json.dumps(meta)})
    return path


def load_exported_policy(path: str | os.PathLike) -> ExportedPolicy:
    """Loads a file written by :func:`export_policy` (torch only, no TorchRL or training code).

    Args:
        path: the ``.pt2`` file.

    Returns:
        :class:`ExportedPolicy` ``(actor, config)``; ``actor`` maps ``[n, observation_dim]`` to
        ``[n, 3]`` for any ``n >= 1`` (for the neighbour-set layout ``[n, observation_dim]``,
        ``[n, k, 7]`` and ``[n, 1]``: see the module docstring).

    Raises:
        ValueError: the file is not a policy export (no metadata) or of an unknown format version.
    """
    extra = {_META_FILE: ""}
    program = torch.export.load(path, extra_files=extra)
    if not extra[_META_FILE]:
        raise ValueError(f"{os.fspath(path)!r} has no {_META_FILE}: not written by export_policy.")
    meta = json.loads(extra[_META_FILE])
    version = meta.pop("format_version", None)
    if version != FORMAT_VERSION:
        raise ValueError(f"{os.fspath(path)!r} has policy format version {version!r}, expected {FORMAT_VERSION}.")
    meta.pop("torch", None)
    # inference only; the runtime checks shapes itself, the per-call guard check costs more than the MLP
    return ExportedPolicy(program.module(check_guards=False).requires_grad_(False), meta)

