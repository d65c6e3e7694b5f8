"""RLPD: Eq. (1) and (2) against brute force, the subset min, masks, ensemble independence,
tiny learning checks, the non-finite guard, snapshots and checkpoints."""
import math
from itertools import combinations

import numpy as np
import pytest

from minihil import encoders, nn, rlpd
from minihil.rlpd import RLPDAgent, RLPDConfig
from minihil.spaces import Box

D, A = 5, 2


def small_config(**kw):
    base = dict(num_qs=4, num_min_qs=2, hidden_dims=(16, 16), batch_size=8, critic_actor_ratio=2)
    return RLPDConfig(**{**base, **kw})


def random_batch(rng, B, obs_dim=D, act_dim=A, **fields):
    b = dict(obs=rng.standard_normal((B, obs_dim)).astype(np.float32),
             action=rng.uniform(-1, 1, (B, act_dim)).astype(np.float32),
             reward=rng.random(B).astype(np.float32),
             next_obs=rng.standard_normal((B, obs_dim)).astype(np.float32),
             mask=(rng.random(B) < 0.8).astype(np.float32))
    b.update(fields)
    return b


# ------------------------------------------------------------------ the target, Eq. (1)

@pytest.mark.parametrize("backup_entropy", [False, True])
def test_target_matches_brute_force_loop(backup_entropy):
    rng = np.random.default_rng(0)
    E, M, B, gamma, alpha = 10, 2, 7, 0.97, 0.3
    next_q_all = rng.standard_normal((E, B))
    reward, mask = rng.random(B), (rng.random(B) < 0.5).astype(float)
    next_logp = rng.standard_normal(B)
    members = rlpd.sample_min_subset(E, M, np.random.default_rng(1))
    y = rlpd.target_q(reward, mask, next_q_all[members], gamma, next_logp, alpha, backup_entropy)
    for i in range(B):
        smallest = min(next_q_all[j, i] for j in members)
        v = smallest - (alpha * next_logp[i] if backup_entropy else 0.0)
        assert y[i] == pytest.approx(reward[i] + gamma * mask[i] * v, rel=1e-5, abs=1e-6)


def test_mask_zero_on_termination_and_one_on_time_limit():
    next_q = np.array([[5.0, 5.0], [3.0, 3.0]])  # min over the subset: 3
    reward = np.array([1.0, 1.0])
    terminated_then_truncated = np.array([0.0, 1.0])
    y = rlpd.target_q(reward, terminated_then_truncated, next_q, 0.9)
    assert y[0] == pytest.approx(1.0)              # termination: no future
    assert y[1] == pytest.approx(1.0 + 0.9 * 3.0)  # time limit: still bootstraps


def test_subset_draw_distinct_uniform_and_deterministic():
    rng = np.random.default_rng(0)
    counts = {pair: 0 for pair in combinations(range(10), 2)}
    n = 9000
    for _ in range(n):
        m = rlpd.sample_min_subset(10, 2, rng)
        assert m.shape == (2,) and m[0] < m[1] and 0 <= m[0] and m[1] < 10
        counts[tuple(int(x) for x in m)] += 1
    expected = n / 45
    # Every pair appears; each count within 5 standard deviations of the uniform expectation.
    assert all(abs(c - expected) < 5 * math.sqrt(expected) for c in counts.values()), counts
    a = [rlpd.sample_min_subset(10, 2, np.random.default_rng(7)) for _ in range(2)]
    np.testing.assert_array_equal(a[0], a[1])


def test_subset_forward_equals_the_full_ensemble_rows():
    rng = np.random.default_rng(0)
    ens = nn.EnsembleMLP(5, [4, 8, 8, 1], rng, layer_norm=True)
    x = nn.Tensor(rng.standard_normal((6, 4)).astype(np.float32))
    members = np.array([1, 3])
    with nn.no_grad():
        full = ens(x).data
    np.testing.assert_allclose(rlpd._ensemble_subset_forward(ens, x, members).data, full[members], rtol=1e-5, atol=1e-6)


def test_agent_target_uses_the_drawn_subset_and_the_current_policy():
    """Recompute the agent's first critic target by hand with a copy of its generator."""
    cfg = small_config(critic_actor_ratio=1, discount=0.9)
    agent = RLPDAgent(D, A, cfg, np.random.default_rng(0))
    batch = random_batch(np.random.default_rng(1), 8)
    rng = np.random.Generator(np.random.PCG64())
    rng.bit_generator.state = agent.rng.bit_generator.state  # the draws update() will make
    target_before = {k: v.copy() for k, v in agent.target_critic.state_dict().items()}
    with nn.no_grad():
        mean, log_std = agent._policy(nn.Tensor(batch["next_obs"]))
        eps = rng.standard_normal(mean.shape).astype(np.float32)
        next_a, _ = rlpd.tanh_gaussian(mean, log_std, eps)
        members = rlpd.sample_min_subset(cfg.num_qs, cfg.num_min_qs, rng)
        q_all = agent._q(agent.target_critic, nn.Tensor(batch["next_obs"]), next_a).data   # (E, B)
    expected_y = batch["reward"] + 0.9 * batch["mask"] * q_all[members].min(axis=0)
    metrics = agent.update(batch)
    assert metrics["q/target"] == pytest.approx(float(expected_y.mean()), rel=1e-5, abs=1e-6)
    assert any(not np.array_equal(v, agent.target_critic.state_dict()[k]) for k, v in target_before.items())



def test_next_actions_of_all_critic_steps_in_one_pass_equal_one_pass_per_step():
    """update() draws a' ~ pi(.|s') for its R critic steps in one policy pass over their next
    observations (_next_policy), with the random draws of the steps in their order (noise, then
    the target subset, minibatch after minibatch): each minibatch's features, actions,
    log-probabilities and subset are those of a pass over that minibatch alone."""
    cfg = small_config(critic_actor_ratio=3)
    agent = RLPDAgent(D, A, cfg, np.random.default_rng(0))
    batch = random_batch(np.random.default_rng(1), 3 * cfg.batch_size)
    minibatches = [{k: np.ascontiguousarray(v[k0::3]) for k, v in batch.items()} for k0 in range(3)]
    state = agent.rng.bit_generator.state
    together = agent._next_policy(minibatches)
    after = agent.rng.bit_generator.state
    agent.rng.bit_generator.state = state  # the same draws, one step after the other
    alone = [agent._next_policy([mb])[0] for mb in minibatches]
    assert agent.rng.bit_generator.state == after and len(together) == 3
    for (f, a, logp, m), (f1, a1, logp1, m1), mb in zip(together, alone, minibatches):
        np.testing.assert_array_equal(f.data, mb["next_obs"])
        np.testing.assert_allclose(a.data, a1.data, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(logp, logp1, rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(m, m1)
        assert a.shape == (cfg.batch_size, A) and logp.shape == (cfg.batch_size,) and m.shape == (cfg.num_min_qs,)
    assert not np.allclose(together[0][1].data, together[1][1].data)  # each minibatch its own rows

# ------------------------------------------------------------------ the losses, Eq. (1)-(2)

def test_losses_match_their_formulas():
    rng = np.random.default_rng(0)
    q, y = rng.standard_normal((3, 4)), rng.standard_normal(4)
    assert rlpd.critic_loss(nn.Tensor(q), y).item() == pytest.approx(np.mean((q - y) ** 2), rel=1e-5)
    logp = rng.standard_normal(4)
    assert rlpd.actor_loss(nn.Tensor(q), nn.Tensor(logp), 0.2).item() == pytest.approx(
        np.mean(0.2 * logp - q.mean(axis=0)), rel=1e-5)
    log_alpha = nn.Parameter(np.array([math.log(0.5)], np.float32))
    loss = rlpd.temperature_loss(log_alpha, logp, target_entropy=-1.0)
    assert loss.item() == pytest.approx(0.5 * (-logp.mean() + 1.0), rel=1e-5)
    loss.backward()
    # Entropy below the target -> the gradient step raises alpha.
    low = nn.Parameter(np.array([0.0], np.float32))
    rlpd.temperature_loss(low, np.full(4, 3.0), target_entropy=-1.0).backward()
    assert low.grad[0] < 0


def test_tanh_gaussian_logp_matches_change_of_variables_and_stays_finite():
    rng = np.random.default_rng(0)
    mean, log_std = rng.standard_normal((5, 3)), rng.uniform(-1, 0.5, (5, 3))
    eps = rng.standard_normal((5, 3))
    a, logp = rlpd.tanh_gaussian(nn.Tensor(mean), nn.Tensor(log_std), eps)
    u, std = mean + np.exp(log_std) * eps, np.exp(log_std)
    naive = (-0.5 * ((u - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
             - np.log(1 - np.tanh(u) ** 2)).sum(-1)
    np.testing.assert_allclose(a.data, np.tanh(u), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(logp.data, naive, rtol=1e-4, atol=1e-4)
    # Far in the tails tanh(u) rounds to 1 in float32, where the naive form is log(0).
    _, logp_far = rlpd.tanh_gaussian(nn.Tensor(np.full((1, 1), 40.0)), nn.Tensor(np.zeros((1, 1))), np.zeros((1, 1)))
    assert np.isfinite(logp_far.data).all()


def test_tanh_gaussian_gradient_check():
    rng = np.random.default_rng(0)
    mean = nn.Tensor(rng.standard_normal((3, 2)), requires_grad=True)
    log_std = nn.Tensor(rng.uniform(-1, 0, (3, 2)), requires_grad=True)
    eps = rng.standard_normal((3, 2))
    assert nn.gradcheck(lambda m, s: rlpd.tanh_gaussian(m, s, eps)[1], [mean, log_std])
    assert nn.gradcheck(lambda m, s: rlpd.tanh_gaussian(m, s, eps)[0], [mean, log_std])


# ------------------------------------------------------------------ the ensemble

def test_ensemble_members_are_independent():
    """The gradient of one member's output touches only that member's weights (no shared layer)."""
    agent = RLPDAgent(D, A, small_config(num_qs=3), np.random.default_rng(0))
    rng = np.random.default_rng(1)
    x = nn.concat([nn.Tensor(rng.standard_normal((4, D))), nn.Tensor(rng.standard_normal((4, A)))], axis=-1)
    k = 1
    q = agent.critic(x)                                                     # (E, B, 1)
    for p in agent.critic.parameters():
        p.grad = None
    q[k].sum().backward()
    params = agent.critic.named_parameters()
    assert len(params) == 2 * 3 + 2 * 2  # 3 linear layers and 2 layer norms, all per member
    for name, p in params.items():
        assert p.shape[0] == 3, f"{name} is not per member: shape {p.shape}"
        g = p.grad
        assert np.abs(g[k]).sum() > 0, name
        others = np.delete(g, k, axis=0)
        assert np.all(others == 0), f"{name}: member {k}'s loss changed other members"


def test_members_start_different_and_targets_start_equal():
    agent = RLPDAgent(D, A, small_config(), np.random.default_rng(0))
    W = agent.critic.layers[-1].W.data
    assert not np.allclose(W[0], W[1])
    for k, v in agent.critic.state_dict().items():
        np.testing.assert_array_equal(v, agent.target_critic.state_dict()[k])


# ------------------------------------------------------------------ the agent

def test_act_shapes_bounds_and_determinism():
    agent = RLPDAgent(D, A, small_config(), np.random.default_rng(0))
    obs = np.random.default_rng(1).standard_normal((6, D)).astype(np.float32)
    a1 = agent.act(obs[0])
    assert a1.shape == (A,) and a1.dtype == np.float32 and np.all(np.abs(a1) <= 1)
    ab = agent.act(obs, rng=np.random.default_rng(3))
    assert ab.shape == (6, A) and np.all(np.abs(ab) <= 1)
    np.testing.assert_array_equal(ab, agent.act(obs, rng=np.random.default_rng(3)))
    np.testing.assert_array_equal(agent.act(obs, deterministic=True), agent.act(obs, deterministic=True))
    assert agent.q_values(obs, ab).shape == (4, 6)
    with pytest.raises(ValueError, match="features"):
        agent.act(np.zeros(D + 1))


def test_update_steps_counts_metrics_and_ignores_extra_keys():
    cfg = small_config()
    agent = RLPDAgent(D, A, cfg, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    batch = random_batch(rng, agent.rows_per_update, done=np.zeros(16), from_demo=np.arange(16) < 8,
                         grasp_action=np.zeros(16, np.int64))
    m = agent.update(batch)
    for key in ("loss/critic", "loss/actor", "loss/temperature", "alpha", "q/mean", "q/std", "q/target",
                "policy/entropy"):
        assert np.isfinite(m[key]), key
    assert agent.num_updates == 1 and agent.num_critic_updates == 2
    assert m["alpha"] == pytest.approx(cfg.init_temperature, rel=1e-2)


def test_actor_step_leaves_critics_alone_and_critic_step_leaves_actor_alone():
    agent = RLPDAgent(D, A, small_config(critic_actor_ratio=1), np.random.default_rng(0))
    batch = random_batch(np.random.default_rng(1), 8)
    b = agent._check_batch(batch)
    critic0, actor0 = agent.critic.state_dict(), agent.actor.state_dict()
    agent._actor_step(b)
    assert all(p.grad is None for p in agent.critic.parameters())  # frozen: no wasted dQ/dphi
    assert all(np.array_equal(v, agent.critic.state_dict()[k]) for k, v in critic0.items())
    assert any(not np.array_equal(v, agent.actor.state_dict()[k]) for k, v in actor0.items())
    actor1 = agent.actor.state_dict()
    agent._critic_step(b)
    assert all(np.array_equal(v, agent.actor.state_dict()[k]) for k, v in actor1.items())


@pytest.mark.parametrize("field, value, match", [
    ("reward", np.full(16, np.nan), "NaN"),
    ("action", np.zeros((16, A + 1)), "action"),
    ("obs", np.zeros((16, D - 1)), "obs"),
    ("mask", np.zeros(15), "mask"),
])
def test_bad_batches_raise_value_error_and_change_nothing(field, value, match):
    agent = RLPDAgent(D, A, small_config(), np.random.default_rng(0))
    before = agent.state_dict()
    batch = random_batch(np.random.default_rng(1), 16)
    batch[field] = value
    with pytest.raises(ValueError, match=match):
        agent.update(batch)
    for k, v in before.items():
        np.testing.assert_array_equal(v, agent.state_dict()[k])
    with pytest.raises(ValueError, match="lacks"):
        agent.update({k: v for k, v in batch.items() if k != "next_obs"})
    with pytest.raises(ValueError, match="minibatches"):
        agent.update(random_batch(np.random.default_rng(1), 15))


def test_non_finite_loss_raises_before_weights_change():
    agent = RLPDAgent(D, A, small_config(), np.random.default_rng(0))
    agent.update(random_batch(np.random.default_rng(1), 16))
    before = agent.state_dict()
    # Finite inputs whose squared error overflows float32: the loss is inf.
    batch = random_batch(np.random.default_rng(2), 16, reward=np.full(16, 3e38, np.float32))
    with pytest.raises(FloatingPointError, match="critic loss"), np.errstate(over="ignore"):
        agent.update(batch)
    after = agent.state_dict()
    for k, v in before.items():
        if k != "rng_state":  # the generator advanced while computing the target
            np.testing.assert_array_equal(v, after[k], err_msg=k)
    agent.update(random_batch(np.random.default_rng(3), 16))  # still usable afterwards


def test_state_dict_round_trip_continues_identically(tmp_path):
    cfg = small_config()
    agent = RLPDAgent(D, A, cfg, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    for _ in range(3):
        agent.update(random_batch(rng, 16))
    path = tmp_path / "agent.npz"
    agent.save(path)
    with np.load(path, allow_pickle=False) as f:  # plain arrays only
        assert "target_critic/layers.0.W" in f.files and "optim/critic/m" in f.files
    other = RLPDAgent(D, A, cfg, np.random.default_rng(99))
    other.load(path)
    assert other.num_updates == 3 and other.num_critic_updates == 6
    batch = random_batch(rng, 16)
    assert agent.update(batch) == other.update(batch)
    for k, v in agent.state_dict().items():
        np.testing.assert_array_equal(v, other.state_dict()[k], err_msg=k)
    with pytest.raises(ValueError, match="dims"):
        RLPDAgent(D + 1, A, cfg, np.random.default_rng(0)).load(path)


def test_load_state_dict_checks_everything_before_changing_anything():
    source = RLPDAgent(D, A, small_config(), np.random.default_rng(0))
    source.update(random_batch(np.random.default_rng(1), 16))
    agent = RLPDAgent(D, A, small_config(), np.random.default_rng(5))
    before = agent.state_dict()
    good = source.state_dict()
    for bad, match in (({k: v for k, v in good.items() if k != "log_alpha"}, "lacks"),
                       ({k: v for k, v in good.items() if k != "optim/actor/v"}, "actor optimizer"),
                       ({**good, "optim/critic/m": good["optim/critic/m"][:-1]}, "critic optimizer")):
        with pytest.raises(ValueError, match=match):
            agent.load_state_dict(bad)
        for k, v in agent.state_dict().items():
            np.testing.assert_array_equal(v, before[k], err_msg=k)


def test_save_writes_exactly_the_given_path(tmp_path):
    agent = RLPDAgent(D, A, small_config(), np.random.default_rng(0))
    agent.save(tmp_path / "agent")  # no ".npz" appended behind the caller's back
    assert [p.name for p in tmp_path.iterdir()] == ["agent"]
    RLPDAgent(D, A, small_config(), np.random.default_rng(1)).load(tmp_path / "agent")


def test_actor_snapshot_reproduces_the_policy():
    learner = RLPDAgent(D, A, small_config(), np.random.default_rng(0))
    learner.update(random_batch(np.random.default_rng(1), 16))
    actor = RLPDAgent(D, A, small_config(), np.random.default_rng(5))
    snapshot = learner.actor_params()
    assert all(k.startswith("actor/") for k in snapshot)
    actor.load_actor_params(snapshot)
    obs = np.random.default_rng(2).standard_normal((4, D)).astype(np.float32)
    np.testing.assert_array_equal(actor.act(obs, deterministic=True), learner.act(obs, deterministic=True))
    with pytest.raises(ValueError):
        actor.load_actor_params({**snapshot, "critic/x": np.zeros(1)})


def test_the_actor_side_policy_holds_the_actor_alone_and_acts_like_the_learner():
    learner = RLPDAgent(D, A, small_config(), np.random.default_rng(0))
    learner.update(random_batch(np.random.default_rng(1), 16))
    policy = rlpd.Policy(D, A, small_config(), np.random.default_rng(5))
    assert not hasattr(policy, "critic") and not hasattr(policy, "critic_opt")
    policy.load_actor_params(learner.actor_params())
    obs = np.random.default_rng(2).standard_normal((4, D)).astype(np.float32)
    np.testing.assert_array_equal(policy.act(obs, deterministic=True), learner.act(obs, deterministic=True))
    np.testing.assert_array_equal(policy.act(obs, np.random.default_rng(3)), learner.act(obs, np.random.default_rng(3)))
    # a snapshot of another size is refused whole, and the policy stays as it was
    before = policy.act(obs, deterministic=True)
    other = RLPDAgent(D, A, small_config(hidden_dims=(8, 8)), np.random.default_rng(0))
    with pytest.raises(ValueError, match="do not fit"):
        policy.load_actor_params(other.actor_params())
    np.testing.assert_array_equal(policy.act(obs, deterministic=True), before)


def test_config_for_task_uses_the_paper_discounts():
    assert RLPDConfig.for_task("flip").discount == 0.985
    assert RLPDConfig.for_task("insert").discount == 0.97
    assert RLPDConfig.for_task("insert", num_qs=2).num_qs == 2
    with pytest.raises(ValueError, match="known tasks"):
        RLPDConfig.for_task("stack")
    with pytest.raises(ValueError, match="num_min_qs"):
        RLPDConfig(num_qs=2, num_min_qs=3)


# ------------------------------------------------------------------ tiny learning checks (seconds)

def test_critic_converges_to_the_constant_reward_fixed_point():
    """r = 1 always, never terminating, gamma = 0.5: Q = 1 / (1 - gamma) = 2 for every policy."""
    cfg = small_config(hidden_dims=(32, 32), discount=0.5, batch_size=32, critic_actor_ratio=1,
                       critic_lr=3e-3, tau=0.05)
    agent = RLPDAgent(3, 1, cfg, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    for _ in range(300):
        agent.update(random_batch(rng, 32, obs_dim=3, act_dim=1, reward=np.ones(32), mask=np.ones(32)))
    obs = rng.standard_normal((64, 3)).astype(np.float32)
    q = agent.q_values(obs, rng.uniform(-1, 1, (64, 1)))
    assert abs(q.mean() - 2.0) < 0.1, q.mean()


def test_actor_moves_toward_higher_q_on_a_one_dimensional_bandit():
    """One state, reward -(a - 0.5)^2, gamma = 0: the deterministic action should approach 0.5."""
    cfg = small_config(hidden_dims=(32, 32), discount=0.0, batch_size=64, critic_actor_ratio=1,
                       critic_lr=3e-3, actor_lr=3e-3, init_temperature=1e-3)
    agent = RLPDAgent(1, 1, cfg, np.random.default_rng(0))
    rng = np.random.default_rng(1)
    obs = np.zeros((64, 1), np.float32)
    start = float(agent.act(np.zeros(1), deterministic=True)[0])
    for _ in range(300):
        a = rng.uniform(-1, 1, (64, 1)).astype(np.float32)
        agent.update(dict(obs=obs, action=a, reward=-(a[:, 0] - 0.5) ** 2, next_obs=obs, mask=np.zeros(64)))
    end = float(agent.act(np.zeros(1), deterministic=True)[0])
    assert abs(end - 0.5) < 0.15 and abs(end - 0.5) < abs(start - 0.5), (start, end)


# ------------------------------------------------------------------ the observation -> features step

SPACE = {"tcp_vel": Box((2,), np.float32, -1, 1), "tcp_pose": Box((3,), np.float32, -1, 1),
         "wrist": Box((4, 4, 3), np.uint8, 0, 255)}


def test_state_features_use_float_vectors_in_sorted_order():
    keys = encoders.state_keys(SPACE)
    assert keys == ["tcp_pose", "tcp_vel"]
    assert encoders.obs_dim(SPACE, keys) == 5
    obs = {"tcp_vel": np.array([4, 5]), "tcp_pose": np.array([1, 2, 3]), "wrist": np.zeros((4, 4, 3), np.uint8)}
    f = encoders.flatten_obs(obs, keys)
    assert f.dtype == np.float32
    np.testing.assert_array_equal(f, [1, 2, 3, 4, 5])
    batch = {k: np.stack([v, v]) for k, v in obs.items()}
    assert encoders.flatten_obs(batch, keys).shape == (2, 5)
    with pytest.raises(ValueError, match="lacks"):
        encoders.flatten_obs({"tcp_vel": obs["tcp_vel"]}, keys)


def test_agent_with_an_encoder_takes_dict_observations():
    keys = encoders.state_keys(SPACE)
    enc = encoders.StateEncoder(keys, SPACE)
    agent = RLPDAgent(enc.dim, A, small_config(), np.random.default_rng(0), encoder=enc)
    rng = np.random.default_rng(1)

    def obs(n):
        return {"tcp_pose": rng.standard_normal((n, 3)), "tcp_vel": rng.standard_normal((n, 2)),
                "wrist": np.zeros((n, 4, 4, 3), np.uint8)}
    batch = dict(obs=obs(16), action=rng.uniform(-1, 1, (16, A)), reward=np.ones(16),
                 next_obs=obs(16), mask=np.ones(16))
    m = agent.update(batch)
    assert np.isfinite(m["loss/critic"])
    assert agent.act(obs(3)).shape == (3, A)
    flat = encoders.flatten_batch(batch, keys)
    plain = RLPDAgent(enc.dim, A, small_config(), np.random.default_rng(0))
    assert plain.update(flat)["q/target"] == pytest.approx(m["q/target"])


class LinearEncoder(nn.Module):
    """A trainable encoder standing in for the vision encoder: features = tanh(obs @ W + b)."""

    def __init__(self, in_dim, dim, rng):
        self.dim = dim
        self.layer = nn.Linear(in_dim, dim, rng)

    def forward(self, obs):
        return nn.tanh(self.layer(nn.Tensor(np.asarray(obs["x"], np.float32))))


def test_a_trainable_encoder_learns_through_the_critic_loss_only():
    enc = LinearEncoder(3, D, np.random.default_rng(0))
    agent = RLPDAgent(D, A, small_config(critic_actor_ratio=1), np.random.default_rng(1), encoder=enc)
    rng = np.random.default_rng(2)
    batch = dict(obs={"x": rng.standard_normal((8, 3))}, action=rng.uniform(-1, 1, (8, A)),
                 reward=rng.random(8), next_obs={"x": rng.standard_normal((8, 3))}, mask=np.ones(8))
    b = agent._check_batch(batch)
    w0 = enc.layer.W.data.copy()
    agent._actor_step(b)
    np.testing.assert_array_equal(enc.layer.W.data, w0)  # the actor sees detached features
    agent._critic_step(b)
    assert not np.array_equal(enc.layer.W.data, w0)       # the critic loss trains the encoder
    snapshot = agent.actor_params()
    assert any(k.startswith("encoder/") for k in snapshot)
    other = RLPDAgent(D, A, small_config(critic_actor_ratio=1), np.random.default_rng(5),
                      encoder=LinearEncoder(3, D, np.random.default_rng(9)))
    other.load_actor_params(snapshot)
    obs = {"x": rng.standard_normal((4, 3))}
    np.testing.assert_array_equal(other.act(obs, deterministic=True), agent.act(obs, deterministic=True))


def test_flatten_obs_scales_the_insert_target_to_centimetres():
    # insert needs ~1 mm precision: a 1 mm slot offset must reach the networks as 0.1, not 0.001
    # (unscaled, the measured policy ignored it and scored 0.00; see encoders.STATE_SCALES).
    from minihil import encoders
    obs = {"target_pose": np.array([0.001, 0, 0, 1, 0.01, 0, 0], np.float32),
           "tcp_vel": np.array([0.5, 0, 0, 0, 0, 0], np.float32)}
    x = encoders.flatten_obs(obs, ["target_pose", "tcp_vel"])
    assert x.dtype == np.float32 and x.shape == (13,)
    np.testing.assert_allclose(x[:7], [0.1, 0, 0, 1, 0.1, 0, 0], rtol=1e-6)
    np.testing.assert_allclose(x[7:], obs["tcp_vel"])  # entries not listed are left as they are
    batch = {k: np.stack([v, v]) for k, v in obs.items()}
    np.testing.assert_allclose(encoders.flatten_obs(batch, ["target_pose", "tcp_vel"]), np.stack([x, x]))
