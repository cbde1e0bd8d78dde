"""Tests of the planner-guided learner: teacher labels, the distillation loss, the DAgger loop."""
import dataclasses

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase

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


def test_q_filtered_cloning_keeps_only_states_where_the_critic_prefers_the_teacher():
    torch.manual_seed(3)
    actor = make_actor(6, num_cells=[8])
    best = torch.rand(12, 1, 3) * 2.9 + 0.1  # the critic's favourite action per state

    class Critic(TensorDictModuleBase):  # Q(s, a) = -||a - best(s)||^2, best indexed by the state's first feature
        in_keys = [("agents", "observation"), ("agents", "action")]
        out_keys = [("agents", "state_action_value")]

        def forward(self, td):
            idx = td["agents", "observation"][:, 0, 0].long()
            return td.set(("agents", "state_action_value"),
                          -(td["agents", "action"] - best[idx]).pow(2).sum(-1, keepdim=True))

    obs = torch.randn(12, 1, 6)
    obs[:, 0, 0] = torch.arange(12.0)
    teacher = torch.rand(12, 1, 3) * 2.9 + 0.1
    teacher[:4] = best[:4]  # the teacher is the critic's favourite in the first four states
    weight = torch.ones(12, 1)
    weight[1] = 0.0  # one of them is unlabelled
    td = TensorDict({("agents", "observation"): obs, ("agents", "teacher_action"): teacher,
                     ("agents", "teacher_weight"): weight}, [12])
    out = ActionDistillationLoss(actor, value_network=Critic())(td)
    action = actor(TensorDict({("agents", "observation"): obs}, [12]))["agents", "action"].detach()
    kept = []
    for s in range(12):  # brute force, state by state
        q_teacher = -float(((teacher[s] - best[s]) ** 2).sum())
        q_actor = -float(((action[s] - best[s]) ** 2).sum())
        kept.append(float(weight[s, 0] > 0 and q_teacher > q_actor))
    kept = torch.tensor(kept).unsqueeze(-1)
    assert 3 <= kept.sum() < 11  # both outcomes occur
    err = (((action - teacher) / 2.9) ** 2).mean(-1)
    torch.testing.assert_close(out["loss_distillation"], (kept * err).sum() / weight.sum())
    assert out["q_filter_fraction"].item() == pytest.approx(kept.sum().item() / weight.sum().item())
    out["loss_distillation"].backward()
    assert all(p.grad is not None for p in actor.parameters())


def test_the_flat_view_of_the_set_actor_is_the_same_actor_and_trains_its_parameters():
    from torchrl_ctfde.modules import flatten_neighbour_set_input, make_neighbour_set_actor

    torch.manual_seed(4)
    actor = make_neighbour_set_actor(10, k=3, num_cells=(16,), set_cells=(8,))
    agents = {"observation": torch.randn(4, 5, 10), "neighbour_set": torch.rand(4, 5, 3, 7),
              "path_share": torch.rand(4, 5, 1)}
    td = TensorDict({"agents": agents}, [4])
    flat = TensorDict({("agents", "policy_input"): flatten_neighbour_set_input(*agents.values())}, [4])
    view = actor.flat_view()
    torch.testing.assert_close(view(flat.clone())["agents", "action"], actor(td.clone())["agents", "action"])
    before = actor(td.clone())["agents", "action"].detach()
    optim = torch.optim.SGD(view.parameters(), lr=0.5)
    view(flat.clone())["agents", "action"].sum().backward()
    optim.step()
    assert not torch.allclose(actor(td.clone())["agents", "action"], before)  # the view's step moved the actor
    with pytest.raises(ValueError, match="must have 32 features"):
        view(TensorDict({("agents", "policy_input"): torch.zeros(4, 5, 31)}, [4]))


def test_uav_transitions_keep_the_uavs_not_yet_home_of_the_envs_still_flying():
    from torchrl_ctfde.planners import FixedIFDSPolicy
    from torchrl_ctfde.training import build_env
    from torchrl_ctfde.training.guided_maddpg import uav_transitions

    cfg = load_train_config("algo=lookahead_guided_maddpg")
    env = build_env(cfg.env, cfg.algo, num_envs=3, seed=5)
    root = env.reset()
    for _ in range(200):  # fly until some UAVs are home at the state a step starts from
        td, root = env.step_and_maybe_reset(FixedIFDSPolicy()(root))
        if td["agents", "info", "reached"].any():
            break
    flying = torch.tensor([True, False, True])
    rows = uav_transitions(td, flying)
    expected = []
    for e in range(3):  # brute force over envs and UAVs
        for i in range(env.base_env.n_uavs):
            if flying[e] and not td["agents", "info", "reached"][e, i, 0]:
                expected.append((e, i))
    assert rows.batch_size[0] == len(expected) > 0
    for r, (e, i) in enumerate(expected):
        agent = td["agents"][e, i]
        want = torch.cat([agent["observation"], agent["neighbour_set"].flatten(), agent["path_share"]])
        torch.testing.assert_close(rows["agents", "policy_input"][r, 0], want)
        torch.testing.assert_close(rows["agents", "action"][r, 0], agent["action"])
        torch.testing.assert_close(rows["next", "agents", "reward"][r, 0], td["next", "agents", "reward"][e, i])
        assert rows["next", "agents", "terminated"][r, 0] == td["next", "agents", "terminated"][e, i]


GUIDED = ["algo=lookahead_guided_maddpg", *SMOKE[1:], "distill.rounds=1", "distill.sizes=[4,6]",
          "finetune.instances=2", "finetune.updates_per_iteration=4", "finetune.batch_size=32",
          "finetune.critic_warmup_iterations=1", "finetune.critic_cells=[32]", "finetune.world_model_cells=[32]"]


def test_guided_maddpg_distils_then_fine_tunes_the_critic_first_and_resumes(tmp_path):
    def run(iterations):
        out = train(load_train_config(*GUIDED, f"finetune.iterations={iterations}"), tmp_path, seed=0)
        return out, torch.load(tmp_path / CHECKPOINT, weights_only=False)["components"]

    _, distilled = run(0)
    first, warm = run(1)
    assert first["iterations"] == 2 and warm["round"] == 1 and warm["finetune"]["iteration"] == 1
    rows = warm["finetune"]["transitions"]["filled"]
    assert rows["agents", "policy_input"].shape[1:] == (1, 65 + 4 * 7 + 1)  # one row per UAV, sizes 4 and 6
    assert rows["agents", "action"].ge(0.1).all() and rows["agents", "action"].le(3.0).all()  # noise kept in the box
    assert pd_equal(warm["actor"], distilled["actor"])  # the critic-only warm-up leaves the distilled actor
    assert warm["finetune"]["critic_optim"]["state"]  # while the critic learned
    _, again = run(2)
    assert again["finetune"]["iteration"] == 2
    assert again["finetune"]["transitions"]["filled"].shape[0] > rows.shape[0]
    assert not pd_equal(again["actor"], distilled["actor"])  # after the warm-up the actor moves
    assert "horizon_mean" in [p.stem for p in (tmp_path / "scalars" / "train").iterdir()]
    fraction = [float(r.split(",")[1]) for r in open(tmp_path / "scalars" / "finetune" / "q_filter_fraction.csv")]
    assert len(fraction) == 1 and 0.0 <= fraction[0] <= 1.0


def pd_equal(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("override, key", [
    ("algo.critic=centralised", "algo.critic"), ("algo.neighbours=0", "algo.neighbours"),
    ("finetune.sigma=-0.1", "finetune.sigma"), ("finetune.actor_lr=0", "finetune.actor_lr"),
    ("finetune.critic_cells=[]", "finetune.critic_cells"), ("finetune.instances=0", "finetune.instances"),
])
def test_bad_fine_tuning_settings_are_refused_naming_the_key(override, key):
    with pytest.raises(Exception, match=key.replace(".", r"\.")):
        load_train_config("algo=lookahead_guided_maddpg", override)


def test_a_finished_distillation_run_resumed_as_guided_maddpg_fine_tunes_its_distilled_actor(tmp_path):
    train(load_train_config(*SMOKE, "distill.rounds=1", "distill.sizes=[4,6]"), tmp_path, seed=0)
    distilled = torch.load(tmp_path / CHECKPOINT, weights_only=False)["components"]
    out = train(load_train_config(*GUIDED, "finetune.iterations=1"), tmp_path, seed=0)
    state = torch.load(tmp_path / CHECKPOINT, weights_only=False)["components"]
    assert out["iterations"] == 2 and state["round"] == 1 and state["finetune"]["iteration"] == 1  # no round again
    assert state["buffer"]["filled"].shape[0] == distilled["buffer"]["filled"].shape[0]
    assert pd_equal(state["actor"], distilled["actor"])  # its warm-up iteration trained the critic only
