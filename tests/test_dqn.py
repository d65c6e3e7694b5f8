"""The grasp critic (HIL-SERL Eq. (3)): action set, target, penalty, gradients, agent."""
import numpy as np
import pytest

from minihil import dqn, nn, rlpd


def test_action_product_both_ways():
    # one gripper: open, stay, close
    assert dqn.index_to_gripper_actions(np.arange(3), 1)[:, 0].tolist() == [0, 1, 2]
    # two grippers: 9 joint actions, every pair exactly once, and back
    pairs = dqn.index_to_gripper_actions(np.arange(9), 2)                  # (9, 2)
    assert pairs.shape == (9, 2)
    assert sorted(map(tuple, pairs.tolist())) == [(i, j) for i in range(3) for j in range(3)]
    assert dqn.gripper_actions_to_index(pairs).tolist() == list(range(9))
    # first gripper most significant: (close, open) is 2*3 + 0
    assert dqn.gripper_actions_to_index(np.array([2, 0])) == 6
    assert dqn.index_to_commands(np.array([6]), 2).tolist() == [[1.0, -1.0]]
    # commands from the env's continuous entries (thresholded at +-0.5)
    assert dqn.commands_to_index(np.array([[-0.9], [0.2], [0.7]])).tolist() == [0, 1, 2]
    assert dqn.commands_to_index(np.array([0.6, -0.6])) == 6
    with pytest.raises(ValueError, match="0..8"):
        dqn.index_to_gripper_actions(np.array([9]), 2)
    with pytest.raises(ValueError, match="integer"):
        dqn.index_to_gripper_actions(np.array([1.5]), 1)
    with pytest.raises(ValueError, match="finite"):
        dqn.commands_to_index(np.array([np.nan]))


def _brute_force_target(reward, mask, q_online, q_target, gamma, double):
    y = []
    for i in range(len(reward)):
        if double:
            best, best_a = -np.inf, None
            for a in range(q_online.shape[1]):      # argmax of the online network ...
                if q_online[i, a] > best:
                    best, best_a = q_online[i, a], a
            v = q_target[i, best_a]                 # ... valued by the target network
        else:
            v = max(q_target[i])
        y.append(reward[i] + (gamma * v if mask[i] else 0.0))
    return np.array(y)


def test_double_dqn_target_against_brute_force_where_argmax_differ():
    rng = np.random.default_rng(0)
    B, K = 32, 9
    q_online = rng.standard_normal((B, K))
    q_target = rng.standard_normal((B, K))
    reward, mask = rng.random(B), (rng.random(B) < 0.7).astype(float)
    differ = q_online.argmax(1) != q_target.argmax(1)
    assert differ.sum() > 10                        # the case the test is about
    for double in (True, False):
        y = dqn.dqn_target(reward, mask, q_online, q_target, 0.98, double=double)
        np.testing.assert_allclose(y, _brute_force_target(reward, mask, q_online, q_target, 0.98, double),
                                   rtol=1e-6)
    y_double = dqn.dqn_target(reward, mask, q_online, q_target, 0.98, double=True)
    y_plain = dqn.dqn_target(reward, mask, q_online, q_target, 0.98, double=False)
    live = differ & (mask == 1)
    assert np.all(y_plain[live] > y_double[live])   # plain max overestimates exactly there
    np.testing.assert_allclose(y_plain[~differ], y_double[~differ], rtol=1e-6)
    # a time limit bootstraps (mask 1), a true termination does not (mask 0)
    assert np.allclose(y_double[mask == 0], reward[mask == 0])


def test_penalty_only_on_real_toggles_and_only_in_grasp_reward():
    reward = np.array([0.0, 0.0, 1.0, 0.0], np.float32)
    changed = np.array([0, 1, 1, 0])
    r = dqn.grasp_reward(reward, changed, -0.1)
    np.testing.assert_allclose(r, [0.0, -0.1, 0.9, 0.0])
    assert reward.tolist() == [0.0, 0.0, 1.0, 0.0]   # the task reward (RLPD's) is untouched
    with pytest.raises(ValueError, match="penalty"):
        dqn.GraspConfig(penalty=0.1)


def test_agent_penalty_reaches_grasp_target_but_not_rlpd():
    """With everything but gripper_changed equal, only the grasp critic's loss moves."""
    rng = np.random.default_rng(1)
    D, A, B = 5, 2, 8
    cfg = rlpd.RLPDConfig(num_qs=2, hidden_dims=(16, 16), batch_size=B, critic_actor_ratio=1)
    batch = dict(obs=rng.standard_normal((B, D)).astype(np.float32),
                 action=rng.uniform(-1, 1, (B, A + 1)).astype(np.float32),
                 reward=np.zeros(B, np.float32), next_obs=rng.standard_normal((B, D)).astype(np.float32),
                 mask=np.ones(B, np.float32), grasp_action=rng.integers(0, 3, B))
    out = []
    for changed in (np.zeros(B), np.ones(B)):
        agent = dqn.GraspAgent(rlpd.RLPDAgent(D, A, cfg, np.random.default_rng(2)),
                               dqn.GraspConfig(hidden_dims=(16, 16), penalty=-0.5), np.random.default_rng(3))
        out.append(agent.update({**batch, "gripper_changed": changed}))
    assert out[0]["loss/critic"] == out[1]["loss/critic"]
    assert out[0]["loss/grasp"] != out[1]["loss/grasp"]


def test_grasp_critic_gradcheck():
    rng = np.random.default_rng(0)
    critic = dqn.GraspCritic(4, dqn.GraspConfig(hidden_dims=(6, 5), n_grippers=2), rng).astype(np.float64)
    x = nn.Tensor(rng.standard_normal((3, 4)), requires_grad=True)
    action = np.array([0, 4, 8])
    y = rng.standard_normal(3)
    params = critic.parameters()
    assert nn.gradcheck(lambda x, *p: dqn.dqn_loss(critic(x), action, y), [x, *params])


def test_grasp_agent_learns_a_one_step_bandit():
    """State sign decides the rewarded action; after training the argmax picks it."""
    rng = np.random.default_rng(0)
    D, A, B = 3, 2, 64
    cfg = rlpd.RLPDConfig(num_qs=2, hidden_dims=(32, 32), batch_size=B, critic_actor_ratio=1)
    agent = dqn.GraspAgent(rlpd.RLPDAgent(D, A, cfg, rng), dqn.GraspConfig(hidden_dims=(32, 32), lr=3e-3), rng)
    for _ in range(300):
        obs = rng.standard_normal((B, D)).astype(np.float32)
        ga = rng.integers(0, 3, B)
        best = np.where(obs[:, 0] > 0, 2, 0)
        agent.update(dict(obs=obs, action=rng.uniform(-1, 1, (B, A + 1)).astype(np.float32),
                          reward=(ga == best).astype(np.float32), next_obs=obs,
                          mask=np.zeros(B, np.float32), grasp_action=ga, gripper_changed=np.zeros(B)))
    test = rng.standard_normal((200, D)).astype(np.float32)
    acts = agent.act(test, rng, deterministic=True)
    assert acts.shape == (200, A + 1)
    want = np.where(test[:, 0] > 0, 1.0, -1.0)
    assert np.mean(acts[:, -1] == want) > 0.9


def test_policy_snapshot_and_checkpoint_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    D, A = 4, 2
    cfg = rlpd.RLPDConfig(num_qs=2, hidden_dims=(8, 8), batch_size=4, critic_actor_ratio=2)
    gcfg = dqn.GraspConfig(hidden_dims=(8, 8))
    agent = dqn.GraspAgent(rlpd.RLPDAgent(D, A, cfg, rng), gcfg, rng)
    batch = dict(obs=rng.standard_normal((8, D)).astype(np.float32),
                 action=rng.uniform(-1, 1, (8, A + 1)).astype(np.float32),
                 reward=rng.random(8).astype(np.float32), next_obs=rng.standard_normal((8, D)).astype(np.float32),
                 mask=np.ones(8, np.float32), grasp_action=rng.integers(0, 3, 8), gripper_changed=np.zeros(8))
    agent.update(batch)
    # the actor's copy (rlpd.Policy + grasp critic) acts exactly like the learner's
    copy = dqn.GraspPolicy(rlpd.Policy(D, A, cfg, np.random.default_rng(9)), gcfg, np.random.default_rng(9))
    copy.load_actor_params(agent.actor_params())
    x = rng.standard_normal((5, D)).astype(np.float32)
    np.testing.assert_array_equal(copy.act(x, None, True), agent.act(x, None, True))
    with pytest.raises(ValueError, match="grasp critic"):
        copy.load_actor_params({k: v for k, v in agent.actor_params().items() if not k.startswith("grasp/")})
    # checkpoint: a fresh agent restored from the state dict continues identically
    state = {k: np.array(v, copy=True) for k, v in agent.state_dict().items()}
    other = dqn.GraspAgent(rlpd.RLPDAgent(D, A, cfg, np.random.default_rng(5)), gcfg, np.random.default_rng(5))
    other.load_state_dict(state)
    m1, m2 = agent.update(batch), other.update(batch)
    assert m1["loss/grasp"] == m2["loss/grasp"] and m1["loss/critic"] == m2["loss/critic"]


def test_epsilon_schedule_and_greedy():
    assert dqn.epsilon_schedule(0, 0.1, 0.01, 100) == pytest.approx(0.1)
    assert dqn.epsilon_schedule(50, 0.1, 0.01, 100) == pytest.approx(0.055)
    assert dqn.epsilon_schedule(10**6, 0.1, 0.01, 100) == pytest.approx(0.01)
    q = np.array([[0.0, 1.0, 0.5]] * 1000)
    rng = np.random.default_rng(0)
    assert np.all(dqn.epsilon_greedy(q, 0.0, rng) == 1)
    frac = np.mean(dqn.epsilon_greedy(q, 0.3, rng) != 1)
    assert 0.15 < frac < 0.25                      # 0.3 * 2/3 of the random picks differ


def test_gripper_changes_match_the_env():
    import minihil.env as E
    env = E.make("pick_insert")
    env.reset(seed=0)
    index = np.array([1, 2, 2, 1, 0, 0, 2, 1, 0])
    flags = [env.step(np.r_[np.zeros(6), dqn.index_to_commands(k, 1)])[4]["gripper_changed"] for k in index]
    assert dqn.gripper_changes(index).tolist() == flags == [0, 1, 0, 0, 1, 0, 1, 0, 1]
