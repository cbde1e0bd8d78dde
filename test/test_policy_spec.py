"""One policy description (PolicySpec) for every consumer, and the config's single source of truth."""

import pytest
import torch
from omegaconf import OmegaConf

from torchrl_ctfde.config import EnvConfig, TrainConfig
from torchrl_ctfde.evaluation import InstanceSpec, load_actor_checkpoint
from torchrl_ctfde.policy_spec import (
    LEGACY_SCENARIO,
    MeanFieldSpec,
    PolicySpec,
    convert_actor_file,
    make_policy_env,
    observation_dim,
)
from torchrl_ctfde.training import build_env, compose_config, policy_spec, variant_defaults



_compose = compose_config


def _transform_settings(env):
    t = env.transform
    t = t[0] if hasattr(t, "__getitem__") else t
    return (t.radius, t.weighting, t.normalize_count, t.eps, t.count_feature, list(t.in_keys), list(t.out_keys))


def test_every_consumer_builds_the_same_env_from_one_spec(tmp_path):
    from torchrl_ctfde.deploy import SwarmRuntime

    cfg = TrainConfig(env=EnvConfig(num_envs=2, max_steps=20), algo=variant_defaults("ctfde_mpc"))
    cfg.model.actor_cells = [16]
    train_env = build_env(cfg.env, cfg.algo, seed=0)
    spec = policy_spec(cfg.env, cfg.algo, cfg.model)
    config = spec.to_config()
    assert PolicySpec.from_config(config) == spec
    assert train_env.observation_spec["agents", "observation"].shape[-1] == spec.observation_dim
    actor = spec.make_actor()
    torch.save({"actor": actor.state_dict(), "config": config}, tmp_path / "actor.pt")
    method = load_actor_checkpoint(tmp_path / "actor.pt")
    assert method.spec == spec and method.name == "ctfde_mpc"
    eval_env = method.make_env(InstanceSpec(n_uavs=6, change_interval=15, seed=3, max_steps=20))
    direct = make_policy_env(spec, num_envs=1, seed=3)
    runtime = SwarmRuntime.from_checkpoint({"actor": actor.state_dict(), "config": config})
    reference = _transform_settings(train_env)
    assert reference[0] == cfg.env.scenario.d_nei == 2.0
    for env in (eval_env, direct):
        assert _transform_settings(env) == reference
        assert env.observation_spec["agents", "observation"].shape[-1] == spec.observation_dim == 65
        assert env.base_env.mode == "ctfde" and env.base_env.n_observed_hazards == spec.n_observed_hazards
    mf = runtime.mean_field[0]
    assert (mf.radius, mf.weighting, mf.normalize_count, mf.eps, mf.count_feature) == reference[:5]
    # the same observation from the same instance through the training env and the evaluation env
    from torchrl_ctfde.evaluation import reset_instances

    a = reset_instances(build_env(cfg.env, cfg.algo, num_envs=1, seed=0), [3])
    b = reset_instances(eval_env, [3])
    torch.testing.assert_close(a["agents", "observation"], b["agents", "observation"])


def test_spec_round_trip_and_observation_width():
    from torchrl_ctfde.envs.make import MEAN_FIELD_COUNT_SCALE

    assert MeanFieldSpec().normalize_count == MEAN_FIELD_COUNT_SCALE == 4.0
    spec = PolicySpec(observation_dim=57, num_cells=(64,), mean_field=MeanFieldSpec(radius=1.5, weighting="uniform"))
    assert spec.n_observed_hazards == 4 and observation_dim(4, spec.mean_field) == 57
    assert PolicySpec.from_config(spec.to_config()) == spec
    with pytest.raises(ValueError, match="observation_dim=58 does not match"):
        PolicySpec(observation_dim=58, n_observed_hazards=4, mean_field=MeanFieldSpec())
    with pytest.raises(ValueError, match="mode must be one of"):
        PolicySpec(observation_dim=32, mode="central")
    with pytest.raises(ValueError, match="mean_field.radius must be > 0"):
        MeanFieldSpec(radius=-1.0)


def test_older_actor_configs_convert_on_load(tmp_path):
    from torchrl_ctfde.envs import ScenarioConfig
    import dataclasses

    # saved before tangent_frame / observation (and ifds_margin, added later) existed
    old_scenario = {k: v for k, v in dataclasses.asdict(ScenarioConfig()).items()
                    if k not in LEGACY_SCENARIO and k != "ifds_margin"}
    spec = PolicySpec.from_config({"observation_dim": 65, "num_cells": [8], "mean_field": True,
                                   "env_kwargs": {"radius": "d_nei", "weighting": "uniform"}, "scenario": old_scenario})
    assert spec.mean_field == MeanFieldSpec(radius=2.0, weighting="uniform", normalize_count=True)
    assert spec.scenario.tangent_frame == "world" and spec.scenario.observation == "absolute"
    assert PolicySpec.from_config({"observation_dim": 32, "num_cells": [8], "mean_field": False}).mean_field is None
    torch.save({"actor": PolicySpec(observation_dim=65, num_cells=(8,), mean_field=MeanFieldSpec()).make_actor()
                .state_dict(), "config": {"observation_dim": 65, "num_cells": [8], "mean_field": True}}, tmp_path / "a.pt")
    out = convert_actor_file(tmp_path / "a.pt", tmp_path / "b.pt")
    assert torch.load(out, weights_only=False)["config"] == PolicySpec.from_config(
        {"observation_dim": 65, "num_cells": [8], "mean_field": True}).to_config()
    torch.save({"actor": {}, "config": {"observation_dim": 65, "num_cells": [8], "mean_field": "yes"}}, tmp_path / "c.pt")
    with pytest.raises(ValueError, match="convert_actor_file"):
        load_actor_checkpoint(tmp_path / "c.pt")


def test_make_policy_env_composes_the_extended_observation():
    from torchrl.envs import CatTensors, check_env_specs

    from torchrl_ctfde.transforms import MeanFieldTransform

    spec = policy_spec(EnvConfig(), variant_defaults("ctfde"))  # the default U6 scenario
    env = make_policy_env(spec, num_envs=2, seed=0)
    check_env_specs(env)
    mean_field, cat = env.transform
    assert isinstance(mean_field, MeanFieldTransform) and isinstance(cat, CatTensors)
    assert env.observation_spec["agents", "observation"].shape == (2, 6, 65)
    assert env.observation_spec["agents", "mean_field_observation"].shape == (2, 6, 33)
    td = env.rollout(3)["next"]
    raw = env.base_env.observation_spec["agents", "observation"].shape[-1]
    torch.testing.assert_close(td["agents", "observation"][..., raw:], td["agents", "mean_field_observation"])


def test_make_policy_env_refuses_a_conflicting_mode():
    spec = PolicySpec(observation_dim=32, mode="ctpde")
    with pytest.raises(ValueError, match="mode='ctfde' disagrees with the policy's 'ctpde'"):
        make_policy_env(spec, num_envs=1, mode="ctfde")


def test_the_ifds_margin_flies_with_the_policy_not_the_instance():
    """A policy trained with an IFDS margin keeps it on any instance's scene; a file saved before the
    field existed reads as 0 (the IFDS it was trained with)."""
    from torchrl_ctfde.envs import ScenarioConfig

    spec = PolicySpec(observation_dim=32, scenario=ScenarioConfig(ifds_margin=0.05))
    env = make_policy_env(spec, num_envs=1, scenario=ScenarioConfig(rho_o=0.6))
    assert env.base_env.scenario.ifds_margin == 0.05 and env.base_env.scenario.rho_o == 0.6
    assert make_policy_env(PolicySpec(observation_dim=32), num_envs=1,
                           scenario=ScenarioConfig(ifds_margin=0.1)).base_env.scenario.ifds_margin == 0.0
    assert PolicySpec.from_config(spec.to_config()).scenario.ifds_margin == 0.05
    older = {k: v for k, v in spec.to_config()["scenario"].items() if k != "ifds_margin"}
    assert PolicySpec.from_config({**spec.to_config(), "scenario": older}).scenario.ifds_margin == 0.0


def test_variant_files_set_their_own_name():
    for variant in ("ctfde_uniform", "ctfde_mpc_fixed", "ctpde_interrupted"):
        cfg = OmegaConf.to_object(_compose(f"algo={variant}"))
        assert cfg.algo.name == variant
        assert policy_spec(cfg.env, cfg.algo).name == variant
    cfg = OmegaConf.to_object(_compose("algo=ctfde_uniform"))
    assert cfg.algo.weighting == "uniform" and cfg.algo.mean_field


def test_the_planning_mode_has_one_key_the_algorithms():
    with pytest.raises(Exception, match="mode"):
        OmegaConf.to_object(_compose("env.mode=ctpde", "algo=ctfde"))  # the env node has no mode
    assert OmegaConf.to_object(_compose("algo=ctfde")).algo.env_mode == "ctfde"
    env = build_env(OmegaConf.to_object(_compose("algo=ctpde", "env.num_envs=1")).env, variant_defaults("ctpde"))
    assert env.base_env.mode == "ctpde"


# ---------------------------------------------------------------------- the neighbour-set layout
def test_the_neighbour_set_layout_round_trips_and_older_files_read_zero():
    spec = PolicySpec(observation_dim=32, num_cells=(16,), neighbours=4)
    assert spec.to_config()["neighbours"] == 4 and PolicySpec.from_config(spec.to_config()) == spec
    older = {k: v for k, v in spec.to_config().items() if k != "neighbours"}
    assert PolicySpec.from_config(older).neighbours == 0
    assert PolicySpec(observation_dim=32).neighbour_set_transform() is None


@pytest.mark.parametrize("kwargs, match", [
    ({"neighbours": -1}, "neighbours must be an int >= 0"),
    ({"neighbours": 2.0}, "neighbours must be an int >= 0"),
    ({"neighbours": True}, "neighbours must be an int >= 0"),
    ({"neighbours": "4"}, "neighbours must be an int >= 0"),
    ({"neighbours": 4, "action_center": (0.825, 3.0, 3.0)}, r"action_center must be None with neighbours=4"),
    ({"neighbours": 4, "action_center": (0.825, 3.0, 3.0), "shield_radius": 0.5}, "action_center must be None"),
])
def test_a_bad_neighbour_set_spec_names_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PolicySpec(observation_dim=32, **kwargs)
    config = {**PolicySpec(observation_dim=32).to_config(), **kwargs}
    with pytest.raises(ValueError, match=r"checkpoint\['config'\]: " + match):
        PolicySpec.from_config(config)


@pytest.mark.parametrize("mean_field", [None, MeanFieldSpec(radius=2.0)])
def test_make_policy_env_appends_the_neighbour_set_after_the_mean_field(mean_field):
    from torchrl.envs import check_env_specs

    from torchrl_ctfde.envs import ScenarioConfig
    from torchrl_ctfde.modules import NeighbourSetActor
    from torchrl_ctfde.transforms import MeanFieldTransform, NeighbourSetTransform

    spec = PolicySpec(observation_dim=observation_dim(5, mean_field), num_cells=(16,), mean_field=mean_field,
                      neighbours=3)
    env = make_policy_env(spec, num_envs=2, n_uavs=6, seed=0, scenario=ScenarioConfig(d_nei=1.5))
    check_env_specs(env)
    kinds = [type(t) for t in env.transform]
    assert kinds[-1] is NeighbourSetTransform and (mean_field is None) == (MeanFieldTransform not in kinds)
    neighbour_set = env.transform[-1]
    assert neighbour_set.k == 3 and neighbour_set.radius == env.base_env.scenario.d_nei == 1.5  # the env's scenario
    assert env.observation_spec["agents", "observation"].shape == (2, 6, spec.observation_dim)
    assert env.observation_spec["agents", "neighbour_set"].shape == (2, 6, 3, 7)
    actor = spec.make_actor()
    assert isinstance(actor, NeighbourSetActor)
    td = env.rollout(4, actor)
    assert td["agents", "action"].shape == (2, 4, 6, 3)
    torch.testing.assert_close(td["next", "agents", "path_share"],
                               td["next", "agents", "info", "path_length"] / env.base_env.scenario.le_total)


def test_make_uav_env_refuses_a_bad_neighbour_count():
    from torchrl_ctfde.envs import make_uav_env

    with pytest.raises(ValueError, match="make_uav_env: neighbours"):
        make_uav_env(num_envs=1, neighbours=-1)
    with pytest.raises(TypeError, match="make_uav_env: neighbours"):
        make_uav_env(num_envs=1, neighbours=1.5)


def test_an_actor_file_of_another_layout_fails_at_load_naming_both(tmp_path):
    sets = PolicySpec(observation_dim=32, num_cells=(8,), neighbours=4)
    flat = PolicySpec(observation_dim=32, num_cells=(8,))
    mean_field = PolicySpec(observation_dim=65, num_cells=(8,), mean_field=MeanFieldSpec(radius=2.0))
    for weights, config, found, wanted in [
        (flat, sets, "flat observation layout (32 features)", "neighbour-set observation layout (32 features"),
        (sets, flat, "neighbour-set observation layout (32 features", "flat observation layout (32 features)"),
        (mean_field, flat, "flat observation layout (65 features)", "flat observation layout (32 features)"),
    ]:
        torch.save({"actor": weights.make_actor().state_dict(), "config": config.to_config()}, tmp_path / "a.pt")
        with pytest.raises(ValueError, match="an observation layout this actor file does not match") as err:
            load_actor_checkpoint(tmp_path / "a.pt")
        message = str(err.value)
        assert message.index(found) < message.index("but its config gives") < message.rindex(wanted)
    # same layout, other widths: the actor's own error, with the layout named
    torch.save({"actor": sets.make_actor().state_dict(),
                "config": PolicySpec(observation_dim=32, num_cells=(16,), neighbours=4).to_config()}, tmp_path / "b.pt")
    with pytest.raises(ValueError, match=r"does not fit make_neighbour_set_actor\(32, 4, num_cells=\[16\]\) "
                                         r"\(neighbour-set observation layout"):
        load_actor_checkpoint(tmp_path / "b.pt")
    torch.save({"actor": sets.make_actor().state_dict(), "config": sets.to_config()}, tmp_path / "c.pt")
    assert load_actor_checkpoint(tmp_path / "c.pt").spec == sets
