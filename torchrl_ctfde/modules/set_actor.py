"""A size-free, permutation-invariant actor over the neighbour-set observation (DeepSets encoder + MLP head).

The actor reads what :class:`~torchrl_ctfde.transforms.NeighbourSetTransform` writes: each UAV's own
observation, its padded set of nearest neighbours and its path-length share. One network, shared by
all UAVs, encodes every present neighbour with the same MLP ``phi``, pools the codes (masked mean
and masked max: the order of the slots does not matter) and maps the pooled code, the own
observation and the share to an action in the box. Nothing in it depends on the number of UAVs,
so one parameter set flies a swarm of any size.
"""
from __future__ import annotations

from typing import Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded
from torchrl.modules import MLP, TanhModule

from torchrl_ctfde.envs.uav_env import ACTION_HIGH, ACTION_LOW
from torchrl_ctfde.validation import check_int, require

__all__ = ["FlatNeighbourSetNet", "NeighbourSetActor", "NeighbourSetNet", "flatten_neighbour_set_input",
           "make_neighbour_set_actor"]

_OBS_KEY = ("agents", "observation")
_SET_KEY = ("agents", "neighbour_set")
_SHARE_KEY = ("agents", "path_share")
_ACTION_KEY = ("agents", "action")


def _cells(name: str, cells, allow_empty: bool) -> list[int]:
    try:
        cells = [check_int(f"{name}[{i}]", c) for i, c in enumerate(cells)]
    except TypeError as err:
        raise TypeError(f"{name} must be a sequence of positive integers, got {cells!r}.") from err
    require(allow_empty or len(cells) > 0, name, "a non-empty sequence of positive integers", cells)
    return cells


class NeighbourSetNet(nn.Module):
    r"""DeepSets network ``(z^i, N^i, s^i) -> h^i``: the pre-activation of the action.

    Every slot of the neighbour set :math:`N^i` ``[*B, n, k', F]`` whose presence flag (its last
    feature) is set is encoded by the same MLP :math:`\phi` (``set_cells``, every layer activated);
    the codes of the present slots are pooled by a masked mean and a masked max, and the network
    :math:`\rho` (``num_cells``) reads

    .. math::

        \left(z^i,\ \operatorname{mean}_{j} \phi(N^i_j),\ \max_{j} \phi(N^i_j),\ |N^i| / k,\ s^i\right).

    An empty set (no neighbour within the radius, or a single UAV) pools to zeros for both the
    mean and the max, with a count of ``0``: since :math:`\phi`'s codes are activated (``ReLU``:
    non-negative), zeros are also the smallest code a present neighbour can give, and the count
    tells the two apart. Absent slots are zeroed before :math:`\phi` and excluded from both pools,
    so whatever they hold (NaN included) changes neither the output nor the gradients.

    The network has no notion of the number of UAVs ``n``, and accepts any number of slots ``k'``
    (``k`` only scales the count feature), so one parameter set runs at every swarm size.
    The last layer starts small (weights ``x 1e-2``, zero bias), as in
    :func:`~torchrl_ctfde.modules.make_actor`: the untrained actor plans near the box mid-point.

    Args:
        observation_dim: size of the own observation ``z^i``.
        k: the number of slots of the layout (the count feature is ``|N^i| / k``).

    Keyword Args:
        set_features: features per slot, presence flag last (``7`` for 3-D positions).
        action_dim: size of the output.
        num_cells: hidden widths of :math:`\rho` (the authors' actor: 256-256).
        set_cells: widths of :math:`\phi` (the last one is the code size).
        activation_class: activation of both MLPs (as :class:`~torchrl.modules.MLP`).
        device: parameters' device.

    Examples:
        >>> import torch
        >>> net = NeighbourSetNet(32, k=4, num_cells=(16,), set_cells=(8,))
        >>> h = net(torch.randn(2, 6, 32), torch.zeros(2, 6, 4, 7), torch.zeros(2, 6, 1))
        >>> h.shape
        torch.Size([2, 6, 3])
        >>> net(torch.randn(1, 24, 32), torch.zeros(1, 24, 2, 7), torch.zeros(1, 24, 1)).shape  # any n, k'
        torch.Size([1, 24, 3])
    """

    def __init__(
        self,
        observation_dim: int,
        k: int,
        *,
        set_features: int = 7,
        action_dim: int = 3,
        num_cells: Sequence[int] = (256, 256),
        set_cells: Sequence[int] = (64, 64),
        activation_class: type[nn.Module] = nn.ReLU,
        device: torch.device | str | None = None,
    ):
        super().__init__()
        self.observation_dim = check_int("observation_dim", observation_dim)
        self.k = check_int("k", k)
        self.set_features = check_int("set_features", set_features, minimum=2)
        self.action_dim = check_int("action_dim", action_dim)
        num_cells = _cells("num_cells", num_cells, allow_empty=True)
        set_cells = _cells("set_cells", set_cells, allow_empty=False)
        self.code_dim = set_cells[-1]
        self.phi = MLP(
            in_features=self.set_features,
            out_features=self.code_dim,
            num_cells=set_cells[:-1],
            activation_class=activation_class,
            activate_last_layer=True,
            device=device,
        )
        self.rho = MLP(
            in_features=self.observation_dim + 2 * self.code_dim + 2,
            out_features=self.action_dim,
            num_cells=num_cells,
            activation_class=activation_class,
            device=device,
        )
        self._nonnegative_codes = issubclass(activation_class, (nn.ReLU, nn.ReLU6, nn.Sigmoid, nn.Softplus))
        with torch.no_grad():
            self.rho[-1].weight.mul_(1e-2)
            self.rho[-1].bias.zero_()

    def pool(self, neighbour_set: torch.Tensor) -> torch.Tensor:
        """``[*B, n, k', F]`` to the pooled code ``[*B, n, 2 code_dim + 1]``: masked mean, masked max, count / k."""
        present = neighbour_set[..., -1:] > 0.5  # [*B, n, k', 1]
        codes = self.phi(torch.where(present, neighbour_set, 0.0))
        mask = present.to(codes.dtype)
        count = mask.sum(-2)  # [*B, n, 1]
        masked = codes * mask  # codes are finite: absent slots were zeroed before phi
        mean = masked.sum(-2) / count.clamp_min(1.0)
        if self._nonnegative_codes:  # zero is then the smallest code, so absent slots cannot win the max
            largest = masked.amax(-2)
        else:
            largest = codes.masked_fill(~present, -torch.inf).amax(-2)
            largest = torch.where(count > 0, largest, 0.0)
        return torch.cat([mean, largest, count / self.k], dim=-1)

    def forward(self, observation: torch.Tensor, neighbour_set: torch.Tensor, path_share: torch.Tensor) -> torch.Tensor:
        if observation.shape[-1] != self.observation_dim:
            raise ValueError(
                f"NeighbourSetNet: the observation must have {self.observation_dim} features, got shape "
                f"{tuple(observation.shape)}."
            )
        if neighbour_set.dim() < 3 or neighbour_set.shape[-1] != self.set_features or \
                neighbour_set.shape[:-2] != observation.shape[:-1]:
            raise ValueError(
                f"NeighbourSetNet: the neighbour set must be [*B, n, k', {self.set_features}] with [*B, n] = "
                f"{tuple(observation.shape[:-1])} (the observation's), got shape {tuple(neighbour_set.shape)}."
            )
        if path_share.shape != (*observation.shape[:-1], 1):
            raise ValueError(
                f"NeighbourSetNet: the path share must be [*B, n, 1] = {(*observation.shape[:-1], 1)}, got shape "
                f"{tuple(path_share.shape)}."
            )
        pooled = self.pool(neighbour_set)
        return self.rho(torch.cat([observation, pooled, path_share.to(pooled.dtype)], dim=-1))


def flatten_neighbour_set_input(observation: torch.Tensor, neighbour_set: torch.Tensor,
                                path_share: torch.Tensor) -> torch.Tensor:
    """``(z^i, N^i, s^i)`` as one ``[*B, n, D + k F + 1]`` vector per UAV, what :class:`FlatNeighbourSetNet` reads.

    Examples:
        >>> import torch
        >>> flatten_neighbour_set_input(torch.zeros(2, 6, 32), torch.zeros(2, 6, 4, 7), torch.zeros(2, 6, 1)).shape
        torch.Size([2, 6, 61])
    """
    return torch.cat([observation, neighbour_set.flatten(-2), path_share.to(observation.dtype)], dim=-1)


class FlatNeighbourSetNet(nn.Module):
    """A :class:`NeighbourSetNet` read from the flat input of :func:`flatten_neighbour_set_input` (same parameters).

    For losses and value estimators whose contract is one observation key (e.g.
    :class:`~torchrl_ctfde.objectives.MultiStepModelValueEstimator`, whose world model imagines
    that key): the vector is split back into the own observation, the ``k`` slots and the share,
    and the wrapped net (not a copy) runs on them, so a gradient step through this view trains the
    actor itself.

    Examples:
        >>> import torch
        >>> net = NeighbourSetNet(32, k=4, num_cells=(16,), set_cells=(8,))
        >>> z, nbrs, share = torch.randn(2, 6, 32), torch.rand(2, 6, 4, 7), torch.rand(2, 6, 1)
        >>> flat = FlatNeighbourSetNet(net)(flatten_neighbour_set_input(z, nbrs, share))
        >>> torch.equal(flat, net(z, nbrs, share))
        True
    """

    def __init__(self, net: NeighbourSetNet):
        super().__init__()
        self.net = net
        self.in_features = net.observation_dim + net.k * net.set_features + 1

    def forward(self, flat: torch.Tensor) -> torch.Tensor:
        net = self.net
        if flat.shape[-1] != self.in_features:
            raise ValueError(f"FlatNeighbourSetNet: the input must have {self.in_features} features "
                             f"(observation {net.observation_dim} + {net.k} x {net.set_features} + 1), "
                             f"got shape {tuple(flat.shape)}.")
        d, set_end = net.observation_dim, net.observation_dim + net.k * net.set_features
        slots = flat[..., d:set_end].unflatten(-1, (net.k, net.set_features))
        return net(flat[..., :d], slots, flat[..., set_end:])


class NeighbourSetActor(TensorDictSequential):
    """Shared-parameter deterministic actor ``a^i = pi(z^i, N^i, s^i)`` over the neighbour-set layout.

    A :class:`NeighbourSetNet` writing the pre-activation ``action_preactivation`` next to the
    action key, then TorchRL's :class:`~torchrl.modules.TanhModule` scaling it into
    ``[action_low, action_high]^action_dim`` (the env's box by default). Invariant to the order of
    the neighbour slots and to the content of the absent ones; runs at any swarm size.

    Args:
        observation_dim: size of the own observation (``env.observation_dim``; the raw one, not
            extended by ``NeighbourSetTransform(concat=True)``).
        k: number of neighbour slots of the layout (``NeighbourSetTransform``'s ``k``).

    Keyword Args:
        num_cells, set_cells, set_features, action_dim, activation_class: as :class:`NeighbourSetNet`.
        action_low, action_high: the action box. Default to the env's
            ``[ACTION_LOW, ACTION_HIGH]``.
        observation_key, neighbour_set_key, path_share_key: what is read. Default to
            ``("agents", "observation" | "neighbour_set" | "path_share")``.
        action_key: what is written. Defaults to ``("agents", "action")``.
        device: parameters' device.

    Examples:
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl_ctfde.envs import UAVPathfindingEnv
        >>> from torchrl_ctfde.modules import NeighbourSetActor
        >>> from torchrl_ctfde.transforms import NeighbourSetTransform
        >>> def env_of(n):
        ...     base = UAVPathfindingEnv(num_envs=2, n_uavs=n, mode="ctfde", seed=0)
        ...     return TransformedEnv(base, NeighbourSetTransform(k=4, scenario=base.scenario))
        >>> actor = NeighbourSetActor(env_of(6).base_env.observation_dim, k=4)
        >>> actor.in_keys
        [('agents', 'observation'), ('agents', 'neighbour_set'), ('agents', 'path_share')]
        >>> a = env_of(6).rollout(3, actor)["agents", "action"]
        >>> a.shape, bool((a >= 0.1).all() and (a <= 3.0).all())
        (torch.Size([2, 3, 6, 3]), True)
        >>> env_of(24).rollout(2, actor)["agents", "action"].shape  # same weights, four times the UAVs
        torch.Size([2, 2, 24, 3])
    """

    def __init__(
        self,
        observation_dim: int,
        k: int,
        *,
        num_cells: Sequence[int] = (256, 256),
        set_cells: Sequence[int] = (64, 64),
        set_features: int = 7,
        action_dim: int = 3,
        activation_class: type[nn.Module] = nn.ReLU,
        action_low: float = ACTION_LOW,
        action_high: float = ACTION_HIGH,
        observation_key: NestedKey = _OBS_KEY,
        neighbour_set_key: NestedKey = _SET_KEY,
        path_share_key: NestedKey = _SHARE_KEY,
        action_key: NestedKey = _ACTION_KEY,
        device: torch.device | str | None = None,
    ):
        require(float(action_low) < float(action_high), "action_low", f"< action_high ({action_high})", action_low)
        net = NeighbourSetNet(
            observation_dim, k, set_features=set_features, action_dim=action_dim, num_cells=num_cells,
            set_cells=set_cells, activation_class=activation_class, device=device,
        )
        head_key = (*action_key[:-1], "action_preactivation") if isinstance(action_key, tuple) \
            else "action_preactivation"
        spec = Bounded(action_low, action_high, shape=(net.action_dim,), device=device)
        super().__init__(
            TensorDictModule(net, in_keys=[observation_key, neighbour_set_key, path_share_key], out_keys=[head_key]),
            TanhModule(in_keys=[head_key], out_keys=[action_key], spec=spec),
        )

    @property
    def net(self) -> NeighbourSetNet:
        """The :class:`NeighbourSetNet` (tensors in, pre-activation out), e.g. for export."""
        return self.module[0].module

    def flat_view(self, input_key: NestedKey = ("agents", "policy_input")) -> TensorDictSequential:
        """This actor reading one key, the :func:`flatten_neighbour_set_input` vector, with its own parameters.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> actor = make_neighbour_set_actor(32, k=4, num_cells=(16,), set_cells=(8,))
            >>> td = TensorDict({"agents": {"observation": torch.randn(5, 6, 32), "neighbour_set": torch.rand(5, 6, 4, 7),
            ...                             "path_share": torch.rand(5, 6, 1)}}, batch_size=[5])
            >>> flat = TensorDict({("agents", "policy_input"): flatten_neighbour_set_input(
            ...     td["agents", "observation"], td["agents", "neighbour_set"], td["agents", "path_share"])}, [5])
            >>> torch.equal(actor.flat_view()(flat)["agents", "action"], actor(td)["agents", "action"])
            True
        """
        head, tanh = self.module[0], self.module[1]
        return TensorDictSequential(
            TensorDictModule(FlatNeighbourSetNet(self.net), in_keys=[input_key], out_keys=list(head.out_keys)),
            tanh,
        )


def make_neighbour_set_actor(
    observation_dim: int,
    k: int,
    num_cells: Sequence[int] = (256, 256),
    set_cells: Sequence[int] = (64, 64),
    device: torch.device | str | None = None,
    **kwargs,
) -> NeighbourSetActor:
    """A :class:`NeighbourSetActor` on the default keys and the env's action box.

    Args:
        observation_dim: size of the own observation.
        k: number of neighbour slots of the layout.
        num_cells: hidden widths of the head MLP (the authors' actor: 256-256).
        set_cells: widths of the per-neighbour encoder.
        device: parameters' device.
        **kwargs: the other keyword arguments of :class:`NeighbourSetActor`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_ctfde.modules import make_neighbour_set_actor
        >>> actor = make_neighbour_set_actor(32, k=4, num_cells=(32, 32), set_cells=(16,))
        >>> td = TensorDict({"agents": {"observation": torch.randn(5, 8, 32),
        ...                             "neighbour_set": torch.zeros(5, 8, 4, 7),
        ...                             "path_share": torch.zeros(5, 8, 1)}}, batch_size=[5])
        >>> actor(td)["agents", "action"].shape
        torch.Size([5, 8, 3])
    """
    return NeighbourSetActor(observation_dim, k, num_cells=num_cells, set_cells=set_cells, device=device, **kwargs)
