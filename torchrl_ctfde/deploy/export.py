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
                                                   # included (absent: LEGACY_SCENARIO)
            "n_observed_hazards": 5,               # optional: inferred from observation_dim
            "mode": "ctfde",                       # optional: "ctfde" (default) or "ctpde"
        },
    }

``mean_field`` holds the keyword arguments of :class:`~torchrl_ctfde.transforms.MeanFieldTransform`
the policy was trained with (``radius``, ``weighting``, ``eps``, ``count_feature``,
``normalize_count``; the transform's own defaults fill the rest); ``None`` means the actor reads
the plain observation ``z^i`` (CTPDE, or CTFDE without mean field).

The exported file is a ``torch.export`` program (``.pt2``) of the actor, ``[n, observation_dim]``
observations to ``[n, 3]`` actions with ``n`` dynamic, plus the config as the extra file
``ctfde_policy.json``. Loading it needs torch only (:func:`load_policy`).
"""
from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import torch
from torch import nn

__all__ = [
    "FORMAT_VERSION",
    "LEGACY_SCENARIO",
    "saved_scenario",
    "ExportedPolicy",
    "build_actor",
    "export_policy",
    "load_policy",
    "make_checkpoint",
    "policy_config",
]

#: Version of the ``ctfde_policy.json`` metadata written by :func:`export_policy`.
FORMAT_VERSION = 1
_META_FILE = "ctfde_policy.json"
_MEAN_FIELD_KEYS = ("radius", "weighting", "eps", "count_feature", "normalize_count")
_MODES = ("ctfde", "ctpde")
_MAX_UAVS = 1 << 16
#: What a saved scenario without ``tangent_frame`` / ``observation`` (an actor saved before they
#: existed) was trained with.
LEGACY_SCENARIO = {"tangent_frame": "world", "observation": "absolute"}


def saved_scenario(scenario: Mapping[str, Any]) -> dict:
    """A scenario dict as a policy was trained with it.

    A complete scenario saved before ``tangent_frame`` and ``observation`` existed (every other
    :class:`~torchrl_ctfde.envs.ScenarioConfig` field present, those two absent) was trained with
    :data:`LEGACY_SCENARIO`: it gets those values, not today's defaults. A partial dict (``{}``,
    ``{"rho_o": 0.6}``) means today's defaults for what it leaves out.

    Examples:
        >>> import dataclasses
        >>> from torchrl_ctfde.deploy.export import saved_scenario
        >>> from torchrl_ctfde.envs import ScenarioConfig
        >>> old = {k: v for k, v in dataclasses.asdict(ScenarioConfig()).items() if k not in ("tangent_frame", "observation")}
        >>> saved_scenario(old)["tangent_frame"], saved_scenario({}).get("tangent_frame", "default")
        ('world', 'default')
    """
    from torchrl_ctfde.envs.scenario import ScenarioConfig

    scenario = dict(scenario)
    older = [f.name for f in dataclasses.fields(ScenarioConfig) if f.name not in LEGACY_SCENARIO]
    if all(k in scenario for k in older) and not any(k in scenario for k in LEGACY_SCENARIO):
        scenario.update(LEGACY_SCENARIO)
    return scenario


class ExportedPolicy(NamedTuple):
    """A loaded policy file: the actor (``[n, observation_dim] -> [n, 3]``) and its config."""

    actor: nn.Module
    config: dict


def _mean_field_extra(mean_field: Mapping | None) -> int:
    return int(bool(mean_field.get("count_feature", True))) if mean_field is not None else 0


def policy_config(config: Mapping[str, Any]) -> dict:
    """Checks a checkpoint's ``"config"`` and returns it completed (``n_observed_hazards``, ``mode``).

    Args:
        config: the ``"config"`` entry of a checkpoint (see the module docstring).

    Returns:
        a JSON-serialisable dict with every field filled in.

    Raises:
        ValueError: a missing or inconsistent field, named in the message.

    Examples:
        >>> from torchrl_ctfde.deploy import policy_config
        >>> cfg = policy_config({"observation_dim": 57, "num_cells": [64],
        ...                      "mean_field": {"radius": 2.0}, "scenario": {}})
        >>> cfg["n_observed_hazards"], cfg["mode"]
        (4, 'ctfde')
    """
    from torchrl_ctfde.envs.scenario import ScenarioConfig

    if not isinstance(config, Mapping):
        raise ValueError(f"checkpoint['config'] must be a dict, got {type(config).__name__}.")
    for key in ("observation_dim", "num_cells", "scenario"):
        if key not in config:
            raise ValueError(f"checkpoint['config'] is missing {key!r} (has {sorted(config)}).")
    obs_dim = config["observation_dim"]
    if isinstance(obs_dim, bool) or not isinstance(obs_dim, int) or obs_dim < 12:
        raise ValueError(f"checkpoint['config']['observation_dim'] must be an int >= 12, got {obs_dim!r}.")
    cells = config["num_cells"]
    if not isinstance(cells, (list, tuple)) or not all(isinstance(c, int) and c > 0 for c in cells):
        raise ValueError(f"checkpoint['config']['num_cells'] must be a list of positive ints, got {cells!r}.")
    mean_field = config.get("mean_field")
    if mean_field is not None:
        if not isinstance(mean_field, Mapping):
            raise ValueError(
                f"checkpoint['config']['mean_field'] must be None or a dict, got {type(mean_field).__name__}."
            )
        unknown = sorted(set(mean_field) - set(_MEAN_FIELD_KEYS))
        if unknown:
            raise ValueError(
                f"checkpoint['config']['mean_field'] has unknown keys {unknown} (allowed: {list(_MEAN_FIELD_KEYS)})."
            )
        mean_field = dict(mean_field)
    scenario = config["scenario"]
    if dataclasses.is_dataclass(scenario):
        scenario = dataclasses.asdict(scenario)
    if not isinstance(scenario, Mapping):
        raise ValueError(f"checkpoint['config']['scenario'] must be a dict, got {type(scenario).__name__}.")
    scenario = saved_scenario(scenario)
    try:
        scenario = dataclasses.asdict(ScenarioConfig(**scenario))
    except TypeError as err:
        raise ValueError(f"checkpoint['config']['scenario'] does not fit ScenarioConfig: {err}") from err
    mode = config.get("mode", "ctfde")
    if mode not in _MODES:
        raise ValueError(f"checkpoint['config']['mode'] must be one of {_MODES}, got {mode!r}.")

    extra = _mean_field_extra(mean_field)
    factor = 2 if mean_field is not None else 1
    slots = config.get("n_observed_hazards")
    if slots is None:
        base = (obs_dim - extra) / factor
        slots = (base - 12) / 4
        if not (slots >= 0 and float(slots).is_integer()):
            raise ValueError(
                f"checkpoint['config']['observation_dim']={obs_dim} is not 12 + 4 k"
                + (f" extended by the mean field (2 (12 + 4 k) + {extra})" if mean_field is not None else "")
                + "; give 'n_observed_hazards' or fix the dimension."
            )
        slots = int(slots)
    elif isinstance(slots, bool) or not isinstance(slots, int) or slots < 0:
        raise ValueError(f"checkpoint['config']['n_observed_hazards'] must be an int >= 0, got {slots!r}.")
    expected = factor * (12 + 4 * slots) + extra
    if expected != obs_dim:
        raise ValueError(
            f"checkpoint['config']['observation_dim']={obs_dim} does not match n_observed_hazards={slots}"
            f" and mean_field={mean_field!r} (expected {expected})."
        )
    # through JSON, so that a config read back from an exported file compares equal
    return json.loads(json.dumps({
        "observation_dim": obs_dim,
        "num_cells": list(cells),
        "mean_field": mean_field,
        "scenario": scenario,
        "n_observed_hazards": slots,
        "mode": mode,
    }))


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


def _read_checkpoint(checkpoint) -> tuple[dict, dict]:
    if isinstance(checkpoint, (str, os.PathLike)):
        checkpoint = torch.load(checkpoint, map_location="cpu", weights_only=True)
    if not isinstance(checkpoint, Mapping):
        raise ValueError(f"checkpoint must be a dict or a file holding one, got {type(checkpoint).__name__}.")
    for key in ("actor", "config"):
        if key not in checkpoint:
            raise ValueError(f"checkpoint is missing {key!r} (has {sorted(checkpoint)}).")
    return checkpoint["actor"], policy_config(checkpoint["config"])


class _ActorOnTensors(nn.Module):
    """The checkpoint's TensorDict actor as a tensor-in, tensor-out module (what gets exported)."""

    def __init__(self, actor: nn.Module, observation_key, action_key):
        super().__init__()
        self.actor = actor
        self.observation_key, self.action_key = observation_key, action_key

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        from tensordict import TensorDict

        td = TensorDict(batch_size=observation.shape[:-1])
        td.set(self.observation_key, observation)
        return self.actor(td).get(self.action_key)


def build_actor(checkpoint) -> tuple[nn.Module, dict]:
    """The checkpoint's actor (a ``TensorDictSequential``) with its weights loaded, and its config."""
    from torchrl_ctfde.modules.actor_critic import make_actor

    state, config = _read_checkpoint(checkpoint)
    actor = make_actor(config["observation_dim"], num_cells=config["num_cells"])
    try:
        actor.load_state_dict(state, strict=True)
    except RuntimeError as err:
        raise ValueError(
            f"checkpoint['actor'] does not fit make_actor({config['observation_dim']}, "
            f"num_cells={config['num_cells']}): {err}"
        ) from err
    return actor.eval(), config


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
        >>> from torchrl_ctfde.deploy import export_policy, load_policy, make_checkpoint
        >>> from torchrl_ctfde.modules.actor_critic import make_actor
        >>> actor = make_actor(16, num_cells=[8])
        >>> ckpt = make_checkpoint(actor, observation_dim=16, num_cells=[8], mean_field=None, scenario={})
        >>> path = export_policy(ckpt, tempfile.mkdtemp() + "/policy.pt2")
        >>> policy = load_policy(path)
        >>> policy.actor(torch.zeros(5, 16)).shape, policy.config["n_observed_hazards"]
        (torch.Size([5, 3]), 1)
    """
    actor, config = build_actor(checkpoint)
    first = actor[0]
    wrapped = _ActorOnTensors(actor, first.in_keys[0], actor.out_keys[-1]).eval()
    example = torch.zeros(2, config["observation_dim"])
    n = torch.export.Dim("n_uavs", min=1, max=_MAX_UAVS)
    with torch.no_grad():
        program = torch.export.export(wrapped, (example,), dynamic_shapes=({0: n},), strict=False)
    meta = {"format_version": FORMAT_VERSION, "torch": torch.__version__, **config}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.export.save(program, path, extra_files={_META_FILE: json.dumps(meta)})
    return path


def load_policy(path: str | os.PathLike) -> ExportedPolicy:
    """Loads a file written by :func:`export_policy` (torch only, no TorchRL or training code).

    Args:
        path: the ``.pt2`` file.

    Returns:
        :class:`ExportedPolicy` ``(actor, config)``; ``actor`` maps ``[n, observation_dim]`` to
        ``[n, 3]`` for any ``n >= 1``.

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
    # the runtime checks shapes itself; the per-call guard check costs more than the MLP
    actor = program.module(check_guards=False)
    actor.requires_grad_(False)  # inference only
    return ExportedPolicy(actor, meta)

