"""GBP engine against exact solutions on linear-Gaussian graphs, and its formulas."""

import numpy as np
import pytest

from swarmcal.factors import Marginal
from swarmcal.gbp import FactorGraph, GBPConfig, JointMarginal, Regulariser, robust_weight, spd_inverse
from swarmcal.lie import Rn

pytestmark = pytest.mark.usefixtures("backend")  # every test on both backends


class LinearFactor:
    """r = sum_i A_i x_i - b with ``A_i (m, d_i)`` and ``b (m,)`` packed in the measurement."""

    name = "linear"

    def __init__(self, dims: tuple[int, ...], m: int) -> None:
        self.dims, self.residual_dim = dims, m
        self.variable_groups = tuple(Rn(d) for d in dims)

    def pack(self, A: list[np.ndarray], b: np.ndarray) -> np.ndarray:
        return np.concatenate([a.reshape(len(b), -1) for a in A] + [b], axis=1)

    def unpack(self, meas):
        out, o, m = [], 0, self.residual_dim
        for d in self.dims:
            out.append(meas[:, o:o + m * d].reshape(-1, m, d))
            o += m * d
        return out, meas[:, o:]

    def linearize(self, values, meas):
        A, b = self.unpack(meas)
        r = sum((a @ x[..., None])[..., 0] for a, x in zip(A, values)) - b
        return r, A


def build_graph(rng, n_vars, d, edges, config):
    """A linear-Gaussian graph: unary factors on every variable, pairwise on ``edges``."""
    g = FactorGraph(config)
    st = g.add_store("x", Rn(d))
    st.add(rng.normal(size=(n_vars, d)) * 3.0)
    unary, pair = LinearFactor((d,), d), LinearFactor((d, d), 2 * d)
    g.add_batch("unary", unary, ["x"])
    g.add_batch("pair", pair, ["x", "x"])
    rows = []  # (variables, A list, b, sigma) to build the dense problem
    A_u = rng.normal(size=(n_vars, d, d)) + 2 * np.eye(d)
    b_u = rng.normal(size=(n_vars, d))
    s_u = rng.uniform(0.5, 2.0, size=(n_vars, d))
    g.add_factors("unary", [np.arange(n_vars)], unary.pack([A_u], b_u), s_u)
    for k in range(n_vars):
        rows.append(([k], [A_u[k]], b_u[k], s_u[k]))
    ei, ej = np.array(edges).T
    A1 = rng.normal(size=(len(ei), 2 * d, d))
    A2 = rng.normal(size=(len(ei), 2 * d, d))
    b = rng.normal(size=(len(ei), 2 * d))
    s = rng.uniform(0.5, 2.0, size=(len(ei), 2 * d))
    g.add_factors("pair", [ei, ej], pair.pack([A1, A2], b), s)
    for k in range(len(ei)):
        rows.append(([ei[k], ej[k]], [A1[k], A2[k]], b[k], s[k]))
    return g, rows


def dense_solution(rows, n_vars, d):
    H = np.zeros((n_vars * d, n_vars * d))
    g = np.zeros(n_vars * d)
    for vs, As, b, s in rows:
        J = np.zeros((len(b), n_vars * d))
        for v, A in zip(vs, As):
            J[:, v * d:(v + 1) * d] = A
        W = np.diag(1 / s**2)
        H += J.T @ W @ J
        g += J.T @ W @ b
    cov = np.linalg.inv(H)
    return (cov @ g).reshape(n_vars, d), cov


def test_linear_tree_exact_marginals():
    rng = np.random.default_rng(0)
    n, d = 12, 2
    edges = [(k, int(rng.integers(0, k))) for k in range(1, n)]  # random tree
    g, rows = build_graph(rng, n, d, edges, GBPConfig(regulariser=Regulariser.off()))
    for _ in range(2 * n):
        g.iterate()
    mean, cov = dense_solution(rows, n, d)
    st = g.stores["x"]
    np.testing.assert_allclose(st.values[:n], mean, atol=1e-8, rtol=0)
    for k in range(n):
        np.testing.assert_allclose(st.covariance()[k], cov[k * d:(k + 1) * d, k * d:(k + 1) * d],
                                   atol=1e-8, rtol=1e-8)


@pytest.mark.parametrize("config", [
    GBPConfig(regulariser=Regulariser.off()),
    GBPConfig(dropout_internal=0.3, seed=3),
    GBPConfig(damping=0.4),
    GBPConfig(),
], ids=["plain", "dropout", "damping", "bounded-regulariser"])
def test_linear_loopy_graph_converges_to_map(config):
    rng = np.random.default_rng(1)
    n, d = 10, 3
    edges = [(k, (k + 1) % n) for k in range(n)] + [(0, 5), (2, 7)]  # loops
    g, rows = build_graph(rng, n, d, edges, config)
    for _ in range(200):
        g.iterate()
    mean, _ = dense_solution(rows, n, d)
    np.testing.assert_allclose(g.stores["x"].values[:n], mean, atol=1e-7)


def test_paper_regulariser_freezes_factors_whose_energy_must_rise():
    """The literal schedule multiplies lambda by 11 at every rise of a factor's energy; factors
    that start at zero energy (unary priors at the start) rise on the way to the optimum, so their
    lambda explodes and the solve stalls, while the bounded default reaches the MAP."""
    rng = np.random.default_rng(1)
    n, d = 10, 3
    edges = [(k, (k + 1) % n) for k in range(n)] + [(0, 5), (2, 7)]
    errors = {}
    for name, reg in (("paper", Regulariser.paper()), ("bounded", Regulariser())):
        g, rows = build_graph(np.random.default_rng(1), n, d, edges, GBPConfig(regulariser=reg))
        for _ in range(200):
            g.iterate()
        mean, _ = dense_solution(rows, n, d)
        errors[name] = np.abs(g.stores["x"].values[:n] - mean).max()
        if name == "paper":
            assert max(b.lam[: b.n].max() for b in g.batches.values()) > 100.0
    assert errors["bounded"] < 1e-7 < 1e-3 < errors["paper"]


def test_messages_follow_moving_linearisation_points():
    """Without re-expressing stored messages a moving linearisation point breaks GBP: with it,
    a tree converges even when every variable starts far away and factors see stale points."""
    rng = np.random.default_rng(2)
    n, d = 8, 2
    edges = [(k, k - 1) for k in range(1, n)]
    g, rows = build_graph(rng, n, d, edges, GBPConfig(dropout_internal=0.5, seed=1,
                                                      regulariser=Regulariser.off()))
    for _ in range(150):
        g.iterate()
    mean, _ = dense_solution(rows, n, d)
    np.testing.assert_allclose(g.stores["x"].values[:n], mean, atol=1e-8)


def test_graph_grows_between_iterations():
    rng = np.random.default_rng(4)
    d = 2
    g = FactorGraph(GBPConfig(regulariser=Regulariser.off()))
    st = g.add_store("x", Rn(d))
    unary, pair = LinearFactor((d,), d), LinearFactor((d, d), 2 * d)
    g.add_batch("unary", unary, ["x"])
    g.add_batch("pair", pair, ["x", "x"])
    rows = []
    st.add(np.zeros((1, d)))
    A, b = np.eye(d)[None], rng.normal(size=(1, d))
    g.add_factors("unary", [np.array([0])], unary.pack([A], b), 0.5)
    rows.append(([0], [A[0]], b[0], np.full(d, 0.5)))
    capacities = set()
    for k in range(1, 40):  # a chain grown one variable at a time, as in incremental operation
        st.add(np.zeros((1, d)))
        A1 = -np.eye(2 * d, d)[None]
        A2 = np.vstack([np.eye(d), np.eye(d)])[None]
        bb = rng.normal(size=(1, 2 * d))
        g.add_factors("pair", [np.array([k - 1]), np.array([k])], pair.pack([A1, A2], bb), 0.3)
        rows.append(([k - 1, k], [A1[0], A2[0]], bb[0], np.full(2 * d, 0.3)))
        for _ in range(3):
            g.iterate()
        capacities.add(len(st.values))
    for _ in range(100):
        g.iterate()
    mean, _ = dense_solution(rows, 40, d)
    np.testing.assert_allclose(st.values[:40], mean, atol=1e-8)
    assert capacities <= {16, 32, 64}  # capacity doubling, not one reallocation per step


def test_regulariser_schedule():
    reg = Regulariser.paper()
    lam = np.array([10.0, 10.0, 10.0])
    prev = np.array([1.0, 1.0, np.nan])
    new = reg.update(lam, np.array([2.0, 1.00005, 5.0]), prev)
    np.testing.assert_allclose(new, [110.0, 10.0 / 9.0, 10.0])  # rise, below threshold, first energy
    capped = Regulariser().update(np.array([10.0, 10.0]), np.array([2.0, 0.0]), np.array([1.0, 1.0]))
    np.testing.assert_allclose(capped, [10.0, 10.0 / 9.0])
    assert Regulariser(threshold=1.0).update(np.array([1.0]), np.array([1.5]), np.array([1.0]))[0] == 1 / 9


def test_robust_kernels():
    E = np.array([0.0, 5.0, 10.0, 30.0, 1e4])
    s = np.minimum(1.0, 20.0 / (10.0 + E))
    np.testing.assert_allclose(robust_weight(E, "dcs", dcs_phi=10.0), s**2)
    assert robust_weight(np.array([30.0]), "dcs")[0] == pytest.approx((20 / 40) ** 2)
    np.testing.assert_allclose(robust_weight(np.array([1.0, 9.0]), "huber", huber_k=2.0), [1.0, 2.0 / 3.0])
    np.testing.assert_allclose(robust_weight(E, "none"), 1.0)


def test_spd_inverse_handles_zero_information_block():
    a = np.zeros((2, 4, 4))
    a[:, :2, :2] = np.eye(2) * 5.0
    inv = spd_inverse(a, jitter=1e-9)
    assert np.all(np.isfinite(inv))
    np.testing.assert_allclose(inv[:, :2, :2], np.broadcast_to(np.eye(2) / 5.0, (2, 2, 2)), rtol=1e-8)


class ArctanFactor:
    """r = atan(x) on R^1: Gauss-Newton from |x0| > 1.39 overshoots further at every step."""

    name = "arctan"
    residual_dim = 1
    variable_groups = (Rn(1),)

    def linearize(self, values, meas):
        (x,) = values
        return np.arctan(x), [(1.0 / (1.0 + x**2))[..., None]]


@pytest.mark.parametrize("x0", [2.0, -3.0, 10.0])
def test_regulariser_turns_a_diverging_run_into_a_converging_one(x0):
    """One variable and one factor: GBP is Gauss-Newton, which diverges from |x0| > 1.39; the
    adaptive regulariser (lambda up on an energy rise) shortens the steps and converges. (The
    paper's literal schedule lets lambda decay to 0 during a long descent, so from x0 = 10 it
    overshoots as Gauss-Newton does; the default's floor keeps it able to react.)"""
    finals = {}
    for name, reg in (("off", Regulariser.off()), ("bounded", Regulariser())):
        g = FactorGraph(GBPConfig(regulariser=reg))
        g.add_store("x", Rn(1)).add(np.array([[x0]]))
        g.add_batch("atan", ArctanFactor(), ["x"])
        g.add_factors("atan", [np.array([0])], None, 1.0)
        with np.errstate(all="ignore"):
            for _ in range(200):
                g.iterate()
        finals[name] = abs(g.stores["x"].values[0, 0])
    assert not finals["off"] < 1.0  # diverged (or NaN)
    assert finals["bounded"] < 1e-8


def test_marginalisation_equals_exact_marginal_on_a_chain():
    """Marginalising the oldest states of a converged linear-Gaussian chain into a prior on the
    oldest kept state leaves the exact marginals of the kept states, and storage shrinks."""
    rng = np.random.default_rng(7)
    n, d, drop = 14, 2, 6
    edges = [(k, k - 1) for k in range(1, n)]
    g, rows = build_graph(rng, n, d, edges, GBPConfig(regulariser=Regulariser.off()))
    for _ in range(2 * n):
        g.iterate()
    mean, cov = dense_solution(rows, n, d)
    remap = g.marginalise({"x": np.arange(drop)})["x"]
    np.testing.assert_array_equal(remap, np.r_[np.full(drop, -1), np.arange(n - drop)])
    st = g.stores["x"]
    assert st.n == n - drop and g.batches["pair"].n == n - 1 - drop and g.batches["unary"].n == n - drop
    for _ in range(2 * n):
        g.iterate()
    np.testing.assert_allclose(st.values[: st.n], mean[drop:], atol=1e-8)
    kept = st.covariance()
    for k in range(n - drop):
        K = k + drop
        np.testing.assert_allclose(kept[k], cov[K * d:(K + 1) * d, K * d:(K + 1) * d], atol=1e-8, rtol=1e-7)


class SometimesNaNFactor(LinearFactor):
    """A linear factor whose second row linearises to NaN (a numerical failure)."""

    def linearize(self, values, meas):
        r, A = super().linearize(values, meas)
        r = r.copy()
        r[1::2] = np.nan
        return r, A


def test_non_finite_messages_never_reach_the_estimate():
    rng = np.random.default_rng(3)
    g = FactorGraph(GBPConfig())
    st = g.add_store("x", Rn(2))
    st.add(rng.normal(size=(4, 2)))
    f = SometimesNaNFactor((2,), 2)
    g.add_batch("u", f, ["x"])
    g.add_factors("u", [np.arange(4)], f.pack([np.broadcast_to(np.eye(2), (4, 2, 2))], np.ones((4, 2))), 1.0)
    with np.errstate(invalid="ignore"):
        for _ in range(60):
            g.iterate()
    assert np.isfinite(st.values[:4]).all() and g.nonfinite > 0
    np.testing.assert_allclose(st.values[0], [1.0, 1.0], atol=1e-8)  # the healthy factor still solves


def _sliding_chains(rng, groups: int, steps: int, window: int, cross: bool, mode: str, lanes=None, shift=None):
    """Linear-Gaussian chains ``x_g(t)`` in R^2, one per group, each with a static parameter ``theta_g``
    seen from every step (loops), optionally cross factors between the groups' states of a step;
    solved by sliding-window GBP (``mode``: "joint" or "messages"). Returns the exact solution, the
    estimates of ``theta`` and of every state (by back-substitution with "joint").

    ``lanes``: a :class:`~swarmcal.marginals.WindowLanes` solved before each marginalisation and carried
    by it; each factor's lanes are ``K`` draws of a generator of its own (seeded 99), then the estimates
    are ``(x, lane steps (K, d))`` (back-substituted through the conditionals' ``offset_lanes``).
    ``shift``: ``(k, K)``, each factor's whitened residual offset by its lane ``k`` of ``K`` (``b - sigma e_k``)."""
    d = 2
    draws = np.random.default_rng(99)
    K = lanes.samples if lanes is not None else shift[1] if shift is not None else 1
    g = FactorGraph(GBPConfig(regulariser=Regulariser.off()))
    st = g.add_store("x", Rn(d))
    unary, pair = LinearFactor((d,), d), LinearFactor((d, d), d)
    g.add_batch("unary", unary, ["x"])
    g.add_batch("pair", pair, ["x", "x"])
    g.add_batch("marginal", Marginal((Rn(d), Rn(d))), ["x", "x"])
    owner = np.arange(groups)
    rows, ids = [], {}            # dense problem over global ids; ids: global id -> store index

    def add(batch, factor, gids, A, b, s, own):
        e = draws.standard_normal((d, K))
        bb = b if shift is None else b - s * e[:, shift[0]]
        row = g.add_factors(batch, [np.array([ids[i]]) for i in gids], factor.pack([a[None] for a in A], bb[None]),
                            s, own)
        if lanes is not None:
            lanes.factor_lanes(g.batches[batch])
            g.batches[batch].lanes[row] = e
        rows.append((gids, A, b, s))

    theta = [("theta", k) for k in owner]
    for k, i in zip(st.add(rng.normal(size=(groups, d)), owner=owner), theta):
        ids[i] = k
    for i in theta:
        add("unary", unary, [i], [np.eye(d)], np.zeros(d), np.full(d, 10.0), i[1])
    conditionals = []
    for t in range(steps):
        if t >= window:
            old = [("x", k, t - window) for k in owner]
            removed = {"x": np.array([ids[i] for i in old])}
            joint = None
            if lanes is not None:
                lanes.solve(g, tol=1e-12)
            if mode == "joint":
                joint = JointMarginal("marginal", [("x", removed["x"])],
                                      [np.array([ids[("x", k, t - window + 1)] for k in owner]),
                                       np.array([ids[i] for i in theta])], owner,
                                      lanes=None if lanes is None else lanes.steps)
            remap = g.marginalise(removed, joint)["x"]
            if joint is not None:
                conditionals.append((old, joint.conditional))
            ids = {i: int(remap[k]) for i, k in ids.items() if remap[k] >= 0}
        new = [("x", k, t) for k in owner]
        for k, i in zip(st.add(rng.normal(size=(groups, d)), owner=owner), new):
            ids[i] = k
        for k, i in zip(owner, new):
            A = [rng.normal(size=(d, d)) + 2 * np.eye(d), rng.normal(size=(d, d)) + 2 * np.eye(d)]
            add("pair", pair, [i, theta[k]], A, rng.normal(size=d), np.full(d, 0.5), k)
            if t == 0:
                add("unary", unary, [i], [np.eye(d)], rng.normal(size=d), np.full(d, 0.3), k)
            else:
                prev = ("x", k, t - 1)
                add("pair", pair, [prev, i], [-np.eye(d), np.eye(d)], rng.normal(size=d), np.full(d, 0.2), k)
        if cross:
            for k in owner[1:]:
                add("pair", pair, [new[k - 1], new[k]], [-np.eye(d), np.eye(d)], rng.normal(size=d),
                    np.full(d, 0.4), k)
        for _ in range(150):
            g.iterate()
    order = sorted({i for r in rows for i in r[0]}, key=str)
    index = {i: n for n, i in enumerate(order)}
    mean, _ = dense_solution([([index[i] for i in r[0]], *r[1:]) for r in rows], len(order), d)
    exact = {i: mean[index[i]] for i in order}
    estimate = {i: st.values[ids[i]].copy() for i in ids}
    if lanes is not None:
        lanes.solve(g, tol=1e-12)
        lane = {i: lanes.steps["x"][ids[i]] for i in ids}
    for old, c in reversed(conditionals):   # back-substitution, newest first
        d_K = np.concatenate([np.array([estimate[("x", k, old[0][2] + 1)] for k in owner]) - c.x_kept[0],
                              np.array([estimate[i] for i in theta]) - c.x_kept[1]], axis=1)
        x = c.x_removed[0] + c.offset + (c.gain @ d_K[..., None])[..., 0]
        estimate.update(zip(old, x))
        if lanes is not None:
            l_K = np.concatenate([np.array([lane[("x", k, old[0][2] + 1)] for k in owner]),
                                  np.array([lane[i] for i in theta])], axis=1)
            lane.update(zip(old, c.offset_lanes + c.gain @ l_K))
    if lanes is not None:
        estimate = {i: (x, lane[i]) for i, x in estimate.items()}
    return exact, estimate


def test_joint_marginalisation_is_exact_in_a_sliding_window():
    """Group by group elimination into a dense factor on (oldest kept state, static parameter) leaves
    a sliding window whose fixed point is the exact solution of the whole problem (linear-Gaussian,
    loopy through the parameters, two independent groups), and back-substituting the stored
    conditionals recovers every eliminated state; folding messages into unary priors does not."""
    exact, est = _sliding_chains(np.random.default_rng(5), 2, 12, 3, cross=False, mode="joint")
    for i, x in exact.items():
        np.testing.assert_allclose(est[i], x, atol=1e-7, err_msg=str(i))
    exact, est = _sliding_chains(np.random.default_rng(5), 2, 12, 3, cross=False, mode="messages")
    assert max(np.abs(est[("theta", k)] - exact[("theta", k)]).max() for k in range(2)) > 1e-3


def test_joint_marginalisation_across_groups_beats_folding():
    """With factors between the groups the other group's states are summarised by their messages:
    not exact, but the parameters end closer to the exact solution than by folding messages."""
    errors = {}
    for mode in ("joint", "messages"):
        exact, est = _sliding_chains(np.random.default_rng(6), 3, 12, 3, cross=True, mode=mode)
        errors[mode] = max(np.abs(est[("theta", k)] - exact[("theta", k)]).max() for k in range(3))
    assert errors["joint"] < 0.5 * errors["messages"]


def test_window_lanes_are_the_windowed_estimators_response():
    """Perturb-and-MAP lanes carried through joint marginalisation (:class:`~swarmcal.marginals.WindowLanes`)
    are the sliding-window estimator's own response to its factors' noise: offsetting every factor's
    whitened residual by its lane-k draw and solving again moves every estimate, in the window and
    back-substituted before it, by lane k's step. Exact (1e-7) where the groups share no factor; with
    factors between the groups, whose messages summarise the other group's states, the lanes move those
    messages' means with their variables' lane steps rather than the messages' own response (an
    approximation: measured 0.016 against responses up to 0.41; asserted below 10% of the largest)."""
    from swarmcal.marginals import WindowLanes

    for groups, cross, tol in ((2, False, 1e-7), (3, True, 0.1)):
        K = 3
        _, base = _sliding_chains(np.random.default_rng(5), groups, 12, 3, cross=cross, mode="joint",
                                  lanes=WindowLanes(K))
        for k in range(K):
            _, moved = _sliding_chains(np.random.default_rng(5), groups, 12, 3, cross=cross, mode="joint",
                                       shift=(k, K))
            response = {i: moved[i] - x for i, (x, _) in base.items()}
            largest = max(np.abs(r).max() for r in response.values())
            assert largest > 0.1
            worst = max(np.abs(response[i] - lane[:, k]).max() for i, (_, lane) in base.items())
            assert worst <= tol * (largest if cross else 1.0), (groups, k, worst, largest)


def test_a_variable_added_after_a_compaction_starts_without_belief_or_prior():
    """Compaction leaves the old contents in the rows past the store's end; a variable added there starts
    with no belief and no unary prior of its own, not the leftovers of the variable that was there."""
    st = FactorGraph(GBPConfig()).add_store("x", Rn(2))
    idx = st.add(np.zeros((3, 2)))
    st.prior_lam[idx], st.prior_eta[idx] = 5.0 * np.eye(2), 1.0
    st.belief_lam[idx], st.belief_eta[idx] = 7.0 * np.eye(2), 2.0
    st.compact(np.array([True, False, False]))
    new = st.add(np.ones((2, 2)))
    for name in ("prior_lam", "prior_eta", "belief_lam", "belief_eta"):
        assert not getattr(st, name)[new].any(), name
    assert st.prior_lam[0].any()   # the kept one keeps its own
