"""The shared argument checks and the one-source-of-truth config: each value has one home."""
import dataclasses
import math

import pytest
from omegaconf import MISSING

from torchrl_ctfde.config import AlgoConfig, ExplorationConfig, ModelConfig, OptimConfig, TrainConfig
from torchrl_ctfde.training import CONF_DIR, variant_defaults
from torchrl_ctfde.validation import check_choice, check_int, check_number, require

VARIANT_FLAGS = ("name", "env_mode", "mean_field")  # every algorithm; MADDPG also needs algo.critic


def test_messages_name_the_key_the_range_and_the_value():
    with pytest.raises(ValueError, match=r"^optim\.x must be > 0, got -1\.$"):
        check_number("optim.x", -1, 0, low_open=True)
    with pytest.raises(ValueError, match=r"must be in \(0, 1\], got 0"):
        check_number("tau", 0, 0, 1, low_open=True)
    with pytest.raises(ValueError, match=r"must be in \[0, 1\), got 1"):
        check_number("p", 1.0, 0, 1, high_open=True)
    with pytest.raises(ValueError, match="finite"):
        require(False, "v", "finite", math.nan)
    for bad in (math.nan, math.inf, True, "1"):
        with pytest.raises(ValueError, match="lr"):
            check_number("lr", bad, 0)
    with pytest.raises(ValueError, match=r"n must be an integer >= 2, got 1"):
        check_int("n", 1, 2)
    with pytest.raises(TypeError, match="n must be an integer"):
        check_int("n", 2.5)
    assert check_int("n", 3.0) == 3 and isinstance(check_int("n", 3.0), int)
    with pytest.raises(ValueError, match=r"mode must be one of \('a', 'b'\), got 'c'"):
        check_choice("mode", "c", ("a", "b"))
    assert check_number("x", 0.5, 0, 1) == 0.5


@pytest.mark.parametrize(
    "make,key",
    [
        (lambda: OptimConfig(actor_lr=0.0), "optim.actor_lr"),
        (lambda: OptimConfig(buffer_size=0), "optim.buffer_size"),
        (lambda: OptimConfig(actor_delay_frames=-1), "optim.actor_delay_frames"),
        (lambda: ModelConfig(critic_cells=[]), "model.critic_cells"),
        (lambda: ModelConfig(actor_init="best"), "model.actor_init"),
        (lambda: ExplorationConfig(sigma_init=0.1, sigma_end=0.2), "exploration.sigma_end"),
        (lambda: ExplorationConfig(anneal_frames=0), "exploration.anneal_frames"),
        (lambda: dataclasses.replace(variant_defaults("ctfde"), gamma=1.5), "algo.gamma"),
        (lambda: dataclasses.replace(variant_defaults("ctfde"), weighting="max"), "algo.weighting"),
        (lambda: TrainConfig(), "algo"),
    ],
)
def test_each_group_checks_its_ranges_naming_the_key(make, key):
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        make()


def test_variant_flags_live_in_the_variant_files_only():
    """AlgoConfig has no default for what makes a variant; every conf/algo file sets (or inherits) each flag."""
    fields = {f.name: f for f in dataclasses.fields(AlgoConfig)}
    for flag in VARIANT_FLAGS:
        assert fields[flag].default is MISSING, flag
    names = sorted(p.stem for p in (CONF_DIR / "algo").glob("*.yaml"))
    assert {"ctpde", "ctfde", "ctfde_mpc", "dec_ddpg", "ctfde_uniform", "ctfde_mpc_fixed", "ctpde_interrupted"} <= set(names)
    table = {n: variant_defaults(n) for n in names}
    for n, cfg in table.items():
        assert cfg.name == n  # a free label, set by each file
    assert (table["ctfde_uniform"].weighting, table["ctfde_mpc_fixed"].horizon) == ("uniform", 5)
    assert [table[n].critic for n in ("ctpde", "ctfde", "ctfde_mpc", "dec_ddpg")] == ["centralised"] * 3 + ["local"]
    assert [table[n].model_based for n in ("ctfde", "ctfde_mpc", "ctfde_mpc_fixed")] == [False, True, True]
    with pytest.raises(ValueError, match="qmix"):
        variant_defaults("qmix")
    # a MADDPG variant must name its critic; an algorithm without a critic must not
    with pytest.raises(ValueError, match="algo.critic"):
        AlgoConfig(name="x", env_mode="ctfde", mean_field=True)
    with pytest.raises(ValueError, match="algo.critic"):
        AlgoConfig(name="x", env_mode="ctfde", mean_field=True, trainer="residual_search", critic="centralised")
    assert table["ifds_residual_search"].critic is None and table["lookahead_distillation"].critic is None
