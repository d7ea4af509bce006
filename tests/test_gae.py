import chex
import jax.numpy as jnp
import numpy as np
from absl.testing import parameterized

from o2v_jax.gae import gae, normalize


def python_gae(rewards, values, bootstrap, terminations, ends, discount, lam):
    """Plain loop, written from the definition: TD errors against the bootstrap value, summed
    with weight (discount*lambda)^k inside an episode, with the correction term
    V'_t - V_{t+1} whenever the recursion continues (zero in ordinary GAE)."""
    T, B = rewards.shape
    adv = np.zeros((T, B))
    for b in range(B):
        for t in range(T):
            total, weight, k = 0.0, 1.0, t
            while True:
                disc = discount * (1.0 - terminations[k, b])
                delta = rewards[k, b] + disc * bootstrap[k, b] - values[k, b]
                total += weight * delta
                continues = k + 1 < T and ends[k, b] == 0
                if not continues:
                    break
                # G_{k+1} enters with weight disc*lambda, V'_k was already counted fully.
                total += weight * disc * lam * (values[k + 1, b] - bootstrap[k, b])
                weight *= disc * lam
                k += 1
            adv[t, b] = total
    return adv


def make_case(seed, T=9, B=3):
    rng = np.random.default_rng(seed)
    rewards = rng.normal(size=(T, B))
    values = rng.normal(size=(T, B))
    bootstrap = rng.normal(size=(T, B))
    ends = np.zeros((T, B))
    terms = np.zeros((T, B))
    ends[2, 0] = terms[2, 0] = 1.0  # termination
    ends[5, 1] = 1.0  # truncation: episode ends, bootstrap kept
    ends[3, 2] = terms[3, 2] = 1.0
    ends[7, 2] = 1.0
    return rewards, values, bootstrap, terms, ends


class GaeTest(parameterized.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    @parameterized.parameters(0, 1, 2)
    def test_matches_python_loop(self, seed):
        r, v, bv, term, end = make_case(seed)
        f = self.variant(lambda *a: gae(*a, 0.97, 0.9))
        out = f(*(jnp.asarray(x, jnp.float32) for x in (r, v, bv, term, end)))
        expected = python_gae(r, v, bv, term, end, 0.97, 0.9)
        chex.assert_shape(out.advantages, r.shape)
        np.testing.assert_allclose(out.advantages, expected, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(out.returns, expected + v, rtol=1e-4, atol=1e-4)

    def test_reduces_to_textbook_recursion(self):
        """With V'_t = V_{t+1} inside episodes: A_t = delta_t + g*l*(1-done_t)*A_{t+1}."""
        r, v, _, term, end = make_case(3)
        last = np.random.default_rng(4).normal(size=v.shape[1])
        bv = np.concatenate([v[1:], last[None]], 0)
        # at episode ends the textbook form bootstraps with whatever V' is given
        bv[end > 0] = np.random.default_rng(5).normal(size=int(end.sum()))
        g, lam = 0.99, 0.95
        expected = np.zeros_like(r)
        acc = np.zeros(r.shape[1])
        for t in reversed(range(r.shape[0])):
            delta = r[t] + g * (1 - term[t]) * bv[t] - v[t]
            acc = delta + g * lam * (1 - end[t]) * (1 - term[t]) * acc * (t + 1 < r.shape[0])
            expected[t] = acc
        out = gae(*(jnp.asarray(x, jnp.float32) for x in (r, v, bv, term, end)), g, lam)
        np.testing.assert_allclose(out.advantages, expected, rtol=1e-4, atol=1e-4)

    def test_hand_computed(self):
        # Two steps, one env, no episode end: lambda-return by hand.
        r = jnp.array([[1.0], [2.0]])
        v = jnp.array([[0.5], [0.25]])
        bv = jnp.array([[0.25], [4.0]])
        z = jnp.zeros((2, 1))
        out = gae(r, v, bv, z, z, 0.5, 0.5)
        g1 = 2.0 + 0.5 * 4.0  # 4.0
        g0 = 1.0 + 0.5 * (0.5 * 0.25 + 0.5 * g1)  # 2.0625
        np.testing.assert_allclose(out.returns[:, 0], [g0, g1], rtol=1e-6)
        # Termination stops the bootstrap, truncation keeps it.
        term = jnp.array([[0.0], [1.0]])
        out = gae(r, v, bv, term, term, 0.5, 0.5)
        np.testing.assert_allclose(out.returns[1, 0], 2.0, rtol=1e-6)
        out = gae(r, v, bv, z, term, 0.5, 0.5)
        np.testing.assert_allclose(out.returns[1, 0], 4.0, rtol=1e-6)

    @chex.variants(with_jit=True, without_jit=True)
    @parameterized.parameters(0, 1)
    def test_brax_advantage_is_one_step_onto_the_next_lambda_return(self, seed):
        """advantage='brax': r_t + g_t V'_t - V_t at episode ends and the last step, else
        r_t + g_t G_{t+1} - V_t with G from the plain loop; the value targets are unchanged."""
        r, v, bv, term, end = make_case(seed)
        f = self.variant(lambda *a: gae(*a, 0.97, 0.9, advantage="brax"))
        out = f(*(jnp.asarray(x, jnp.float32) for x in (r, v, bv, term, end)))
        returns = python_gae(r, v, bv, term, end, 0.97, 0.9) + v
        nxt = np.concatenate([returns[1:], np.zeros_like(returns[:1])], 0)
        last = np.zeros_like(end)
        last[-1] = 1.0
        onto = np.where((end > 0) | (last > 0), bv, nxt)
        expected = r + 0.97 * (1 - term) * onto - v
        np.testing.assert_allclose(out.returns, returns, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(out.advantages, expected, rtol=1e-4, atol=1e-4)
        assert np.abs(expected - (returns - v)).max() > 1e-2  # a different estimator from GAE's

    def test_brax_advantage_is_brax_compute_gae_without_time_limits(self):
        from brax.training.agents.ppo.losses import compute_gae

        r, v, _, term, _ = make_case(6)
        term[:] = 0.0
        term[4, 1] = 1.0
        boot_last = np.random.default_rng(7).normal(size=v.shape[1])
        bv = np.concatenate([v[1:], boot_last[None]], 0)  # V' is the next step's V inside the unroll
        out = gae(*(jnp.asarray(x, jnp.float32) for x in (r, v, bv, term, term)), 0.97, 0.9, advantage="brax")
        vs, adv = compute_gae(truncation=jnp.zeros_like(r), termination=jnp.asarray(term), rewards=jnp.asarray(r),
                              values=jnp.asarray(v), bootstrap_value=jnp.asarray(boot_last), lambda_=0.9,
                              discount=0.97)
        np.testing.assert_allclose(out.returns, vs, rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(out.advantages, adv, rtol=1e-4, atol=1e-4)

    @parameterized.parameters("brax", "gae")
    def test_dropped_time_limits_are_brax_compute_gae_with_truncations(self, advantage):
        """truncations: Brax's compute_gae with its truncation mask, at time limits mid-unroll,
        at the unroll's first and last step, and next to a termination; Brax's advantages for
        advantage='brax' (GAE's keep their own estimator, only the targets are Brax's)."""
        from brax.training.agents.ppo.losses import compute_gae

        rng = np.random.default_rng(11)
        T, B = 8, 4
        r, v = rng.normal(size=(T, B)), rng.normal(size=(T, B))
        trunc, term = np.zeros((T, B)), np.zeros((T, B))
        trunc[3, 0] = trunc[0, 1] = trunc[T - 1, 2] = trunc[5, 3] = 1.0
        term[2, 0] = term[4, 3] = 1.0
        boot_last = rng.normal(size=B)
        # V' is the next step's V inside an episode; at episode ends it is a value Brax never reads.
        bv = np.concatenate([v[1:], boot_last[None]], 0)
        ends = np.maximum(trunc, term)
        bv = np.where(ends > 0, rng.normal(size=(T, B)), bv)
        args = [jnp.asarray(x, jnp.float32) for x in (r, v, bv, term, ends)]
        out = gae(*args, 0.97, 0.9, advantage=advantage, truncations=jnp.asarray(trunc, jnp.float32))
        vs, adv = compute_gae(truncation=jnp.asarray(trunc), termination=jnp.asarray(term), rewards=jnp.asarray(r),
                              values=jnp.asarray(v), bootstrap_value=jnp.asarray(boot_last), lambda_=0.9,
                              discount=0.97)
        np.testing.assert_allclose(out.returns, vs, rtol=1e-4, atol=1e-4)
        if advantage == "brax":
            np.testing.assert_allclose(out.advantages, adv, rtol=1e-4, atol=1e-4)
        np.testing.assert_array_equal(np.asarray(out.advantages)[trunc > 0], 0.0)
        kept = gae(*args, 0.97, 0.9, advantage=advantage)  # the default: time limits bootstrap from V'
        assert np.abs(np.asarray(kept.returns) - np.asarray(vs)).max() > 1e-2

    def test_unknown_advantage_is_an_error(self):
        z = jnp.zeros((2, 1))
        with self.assertRaisesRegex(ValueError, "unknown advantage 'td'"):
            gae(z, z, z, z, z, 0.9, 0.9, advantage="td")

    def test_normalize(self):
        x = jnp.array([1.0, 2.0, 3.0, 6.0])
        y = normalize(x)
        np.testing.assert_allclose([y.mean(), y.std()], [0.0, 1.0], atol=1e-5)


def test_two_mdp_targets_are_two_gaes_from_one_scan():
    """Both MDPs' advantages match the plain loop against their own values; the returns they
    share come from a single backward scan."""
    import jax

    from o2v_jax.agents.common import two_mdp_targets
    from o2v_jax.config import HParams

    rewards, high, bootstrap, terms, ends = make_case(3)
    low = np.random.default_rng(4).normal(size=high.shape)
    hp = HParams(discount=0.9, gae_lambda=0.8)
    extras = {"high": jnp.asarray(high), "low": jnp.asarray(low)}
    args = (jnp.asarray(rewards), jnp.asarray(terms), jnp.asarray(ends), extras, jnp.asarray(bootstrap), hp)
    out = two_mdp_targets(*args, normalize=False, high_value="high", low_value="low")
    for adv, ret, values in (("option_adv", "option_ret", high), ("action_adv", "action_ret", low)):
        expected = python_gae(rewards, values, bootstrap, terms, ends, 0.9, 0.8)
        np.testing.assert_allclose(out[adv], expected, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(out[ret], expected + values, rtol=1e-5, atol=1e-5)
    normalized = two_mdp_targets(*args, normalize=True, high_value="high", low_value="low")
    np.testing.assert_allclose(normalized["action_adv"], normalize(out["action_adv"]), rtol=1e-5, atol=1e-6)
    jaxpr = jax.make_jaxpr(lambda *a: two_mdp_targets(*a, normalize=True, high_value="high", low_value="low"))(*args)
    assert [e.primitive.name for e in jaxpr.jaxpr.eqns].count("scan") == 1
