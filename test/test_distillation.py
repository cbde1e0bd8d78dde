"""Tests of the planner-guided learner: teacher labels, the distillation loss, the DAgger loop."""
import dataclasses

import pytest
import torch
from tensordict import TensorDict

from torchrl_ctfde.envs import ScenarioConfig, UAVPathfindingEnv
from torchrl_ctfde.modules import make_actor
from torchrl_ctfde.objectives import ActionDistillationLoss, teacher_labels
from torchrl_ctfde.planners import LookaheadIFDSPolicy
from torchrl_ctfde.training import CHECKPOINT, load_train_config, train
from torchrl_ctfde.training.lookahead_distillation import LabellingPolicy, check_teacher

SMOKE = ["algo=lookahead_distillation", "experiment=smoke", "distill.instances=2", "distill.horizon=3",
         "distill.batch_size=64", "logger.plots=false"]


def test_teacher_labels_against_brute_force():
    torch.manual_seed(0)
    actions = torch.rand(5, 3) * 2.9 + 0.1
    scores = torch.randint(0, 4, (7, 3, 5)).float()  # integer scores: many ties
    label, weight = teacher_labels(scores, actions, tie_tolerance=0.5)
    for idx in torch.cartesian_prod(torch.arange(7), torch.arange(3)):
        s = scores[tuple(idx)].tolist()
        best = max(range(5), key=lambda a: (s[a], -a))  # the first of equal maxima
        ranked = sorted(s, reverse=True)
        torch.testing.assert_close(label[tuple(idx)], actions[best])
        assert weight[tuple(idx)].item() == float(ranked[0] - ranked[1] > 0.5)
    assert 0 < weight.mean() < 1  # both kinds occur
    with pytest.raises(ValueError, match="tie_tolerance"):
        teacher_labels(scores, actions, tie_tolerance=-1)


def test_distillation_loss_is_the_weighted_box_scaled_error_and_ignores_unlabelled_states():
    torch.manual_seed(1)
    actor = make_actor(6, num_cells=[8])
    obs = torch.randn(10, 1, 6)
    target = torch.rand(10, 1, 3) * 2.9 + 0.1
    weight = (torch.arange(10) % 3 != 0).float().unsqueeze(-1)
    td = TensorDict({("agents", "observation"): obs, ("agents", "teacher_action"): target,
                     ("agents", "teacher_weight"): weight}, [10])
    loss = ActionDistillationLoss(actor)
    out = loss(td)
    action = actor(TensorDict({("agents", "observation"): obs}, [10]))["agents", "action"]
    per_state = (((action - target) / 2.9) ** 2).mean(-1)
    torch.testing.assert_close(out["loss_distillation"], (weight * per_state).sum() / weight.sum())
    assert out["labelled_fraction"].item() == pytest.approx(weight.mean().item())
    # an unlabelled state's target does not move the loss
    changed = td.clone()
    changed["agents", "teacher_action"][0] = 3.0
    torch.testing.assert_close(loss(changed)["loss_distillation"], out["loss_distillation"])
    # keys are TorchRL's set_keys
    renamed = TensorDict({("agents", "observation"): obs, "label": target, "w": weight}, [10])
    loss.set_keys(teacher_action="label", weight="w")
    torch.testing.assert_close(loss(renamed)["loss_distillation"], out["loss_distillation"])


def test_labelling_policy_flies_the_teachers_own_choice_and_labels_the_actors_states():
    env = UAVPathfindingEnv(num_envs=3, n_uavs=6, mode="ctfde", seed=2)
    td = env.reset()
    for _ in range(5):
        td = env.step_and_maybe_reset(LookaheadIFDSPolicy(env.scenario, horizon=3)(td))[1]
    teacher = LookaheadIFDSPolicy(env.scenario, horizon=3)
    want = teacher(td.clone())["agents", "action"]
    flown = LabellingPolicy(teacher)(td.clone())
    torch.testing.assert_close(flown["agents", "action"], want)
    torch.testing.assert_close(flown["agents", "teacher_action"], want)
    actor = make_actor(env.observation_dim, num_cells=[8])
    by_actor = LabellingPolicy(teacher, actor)(td.clone())
    torch.testing.assert_close(by_actor["agents", "teacher_action"], want)
    torch.testing.assert_close(by_actor["agents", "action"], actor(td.clone())["agents", "action"])


def test_a_teacher_of_another_scenario_or_mode_is_refused():
    env = UAVPathfindingEnv(num_envs=1, n_uavs=3, n_targets=2, mode="ctfde", seed=0)
    check_teacher(LookaheadIFDSPolicy(env.scenario, mode="ctfde"), env)
    other = dataclasses.replace(ScenarioConfig(), ifds_margin=0.1)
    with pytest.raises(ValueError, match=r"scenario differs from the env's in \['ifds_margin'\]"):
        check_teacher(LookaheadIFDSPolicy(other, mode="ctfde"), env)
    with pytest.raises(ValueError, match="mode 'ctpde'"):
        check_teacher(LookaheadIFDSPolicy(env.scenario, mode="ctpde"), env)


@pytest.mark.parametrize("override, key", [
    ("distill.sizes=[6,1]", "distill.sizes"), ("distill.sizes=[]", "distill.sizes"),
    ("algo.neighbours=-1", "algo.neighbours"), ("model.actor_head=residual", "algo.neighbours"),
    ("distill.rounds=0", "distill.rounds"), ("distill.tie_tolerance=-1", "distill.tie_tolerance"),
    ("distill.epochs=0", "distill.epochs"),
])
def test_bad_distillation_settings_are_refused_naming_the_key(override, key):
    with pytest.raises(Exception, match=key.replace(".", r"\.")):
        load_train_config("algo=lookahead_distillation", override)


def test_dagger_rounds_aggregate_labelled_states_of_every_size_and_resume(tmp_path):
    cfg = load_train_config(*SMOKE, "distill.rounds=2", "distill.sizes=[4,6]")
    first = train(cfg, tmp_path, seed=0)
    state = torch.load(tmp_path / CHECKPOINT, weights_only=False)
    rows = state["components"]["buffer"]["filled"]
    assert first["iterations"] == 2 and state["components"]["round"] == 2
    assert rows["agents", "teacher_weight"].eq(1).all()  # ties are not stored
    assert rows["agents", "observation"].shape[1:] == (1, 65)  # one row per UAV-state, the CTFDE observation
    assert rows["agents", "neighbour_set"].shape[1:] == (1, 4, 7)  # and its 4 nearest neighbours
    # the harness validated after every round and saved the best round's actor
    assert len([r for r in open(tmp_path / "scalars" / "eval" / "return.csv") if r.strip()]) == 2
    again = train(load_train_config(*SMOKE, "distill.rounds=3", "distill.sizes=[4,6]"), tmp_path, seed=0)
    state = torch.load(tmp_path / CHECKPOINT, weights_only=False)
    assert again["iterations"] == 3 and state["components"]["round"] == 3
    assert state["components"]["buffer"]["filled"].shape[0] > rows.shape[0]
