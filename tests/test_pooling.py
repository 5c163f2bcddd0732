"""Pooling rounds logged by different policies (ipower_cvx.pooling): the mixture against numpy,
the balance heuristic's bias and variance over many seeds against the simulator's true value,
and the checks that name a round."""

from __future__ import annotations

import io
import json
from contextlib import redirect_stderr, redirect_stdout

import numpy as np
import pandas as pd
import pytest

from ipower_cvx import LoggedData, LogValidationError, SoftmaxPolicy, cli, evaluate
from ipower_cvx.pooling import load_loggers, pooled, round_table
from ipower_cvx.simulators.bandit import BanditSimulator

N0, N1 = 300, 900


@pytest.fixture(scope="module")
def rounds():
    """Two rounds of a 5-action bandit: the simulator's logging policy, then a very different
    one (its logits reversed and tripled), and a target policy unlike either."""
    sim = BanditSimulator("softmax", 4, 5, 200, seed=1)
    p0 = sim.logging_policy
    p1 = SoftmaxPolicy(3 * p0.theta[::-1], features=p0.features, n_actions=5)
    target = SoftmaxPolicy(np.roll(p0.theta, 1, axis=0) * 2, features=p0.features, n_actions=5)
    return sim, p0, p1, target


def _softmax(theta, X):
    z = np.hstack([X, np.ones((len(X), 1))]) @ theta.T
    e = np.exp(z - z.max(axis=1, keepdims=True))
    return e / e.sum(axis=1, keepdims=True)


def _log(sim, p0, p1, seed: int) -> pd.DataFrame:
    return pd.concat([sim.sample(N0, 2 * seed, p0).assign(round=0),
                      sim.sample(N1, 2 * seed + 1, p1).assign(round=1)], ignore_index=True)


def _save(tmp_path, *policies) -> list[str]:
    paths = []
    for j, policy in enumerate(policies):
        policy.save(tmp_path / f"p{j}.json")
        paths.append(str(tmp_path / f"p{j}.json"))
    return paths


def test_the_mixture_is_the_loggers_weighted_by_their_rows(rounds, tmp_path):
    sim, p0, p1, _ = rounds
    frame = _log(sim, p0, p1, 0)
    data = LoggedData.from_frame(frame, logger_column="round")
    paths = _save(tmp_path, p0, p1)
    X, a = frame[list(p0.features)].to_numpy(), frame["action"].to_numpy()
    rows = np.arange(len(a))
    q = (N0 * _softmax(p0.theta, X)[rows, a] + N1 * _softmax(p1.theta, X)[rows, a]) / (N0 + N1)
    mixed = pooled(data, load_loggers(paths), "round", paths)
    np.testing.assert_allclose(np.exp(mixed.log_propensities), q, rtol=1e-12)
    # as deployed with act --epsilon 0.2, round 1's logger is another distribution, which
    # its rows' logged propensities refute
    with pytest.raises(LogValidationError, match="round 1 did not log the propensities"):
        pooled(data, load_loggers([paths[0], paths[1] + "@epsilon=0.2"]), "round", paths)


def test_a_logger_that_did_not_log_its_round_is_one_line(rounds, tmp_path):
    sim, p0, p1, _ = rounds
    data = LoggedData.from_frame(_log(sim, p0, p1, 0), logger_column="round")
    paths = _save(tmp_path, p0, p1)
    with pytest.raises(LogValidationError) as swapped:
        pooled(data, load_loggers(paths[::-1]), "round", paths[::-1])
    assert "round 0 did not log the propensities of" in str(swapped.value)
    assert (swapped.value.n_bad, swapped.value.first_row) == (N0, 0)
    with pytest.raises(LogValidationError, match="round 1 has no logger policy"):
        pooled(data, load_loggers(paths[:1]), "round", paths[:1])


def test_the_balance_heuristic_is_unbiased_with_less_variance(rounds):
    """200 seeds of two rounds: the mean of each estimate within 3 standard errors of the true
    value, and the balance heuristic's variance below the per-row propensities'."""
    sim, p0, p1, target = rounds
    from ipower_cvx.scoring import Scorer

    loggers = (Scorer(p0), Scorer(p1))  # the policies themselves, as deployed
    truth = sim.true_value(target)
    own, mixed = [], []
    for seed in range(200):
        data = LoggedData.from_frame(_log(sim, p0, p1, seed), logger_column="round")
        own.append(evaluate(target, data)[0].ips)
        mixed.append(evaluate(target, pooled(data, loggers))[0].ips)
    for values in (own, mixed):
        se = np.std(values, ddof=1) / np.sqrt(len(values))
        assert abs(np.mean(values) - truth) < 3 * se, (np.mean(values), truth, se)
    assert np.var(mixed, ddof=1) < np.var(own, ddof=1)


def test_the_round_table_counts_rows_and_ess(rounds):
    sim, p0, p1, target = rounds
    data = LoggedData.from_frame(_log(sim, p0, p1, 3), logger_column="round")
    table = round_table(data, target)
    frame = _log(sim, p0, p1, 3)
    X, a = frame[list(p0.features)].to_numpy(), frame["action"].to_numpy()
    w = _softmax(target.theta, X)[np.arange(len(a)), a] / frame["propensity"].to_numpy()
    for j, row in enumerate(table):
        wj = w[frame["round"].to_numpy() == j]
        assert row["rows"] == wj.size
        assert row["ess"] == pytest.approx(wj.sum() ** 2 / (wj ** 2).sum(), rel=1e-9)


def _cli(*argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stderr(err), redirect_stdout(out):
        code = cli.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def test_the_command_line_pools_or_refuses_in_one_line(rounds, tmp_path):
    sim, p0, p1, target = rounds
    _log(sim, p0, p1, 0).to_parquet(tmp_path / "logs.parquet", index=False)
    paths = _save(tmp_path, p0, p1)
    flags = ["--logger-column", "round", "--logger-policies", ",".join(paths)]
    code, out, err = _cli("fit", tmp_path / "logs.parquet", "--policy", "softmax",
                          "--iterations", 2, "--json", *flags)
    assert code == 0, err
    assert [(r["round"], r["rows"]) for r in json.loads(out)["rounds"]] == [(0, N0), (1, N1)]
    target.save(tmp_path / "t.json")
    code, out, err = _cli("evaluate", tmp_path / "t.json", tmp_path / "logs.parquet", "--json",
                          *flags)
    data = pooled(LoggedData.from_frame(_log(sim, p0, p1, 0), logger_column="round"),
                  load_loggers(paths))
    assert code == 0 and json.loads(out)["ips"] == pytest.approx(evaluate(target, data)[0].ips,
                                                                 rel=1e-12)
    alone = ["fit", tmp_path / "logs.parquet", "--policy", "softmax", "--iterations", 2,
             "--json", "--logger-column", "round"]
    tables = [json.loads(_cli(*alone, *more)[1])["rounds"]
              for more in ([], ["--stream"], ["--stream", "--cache-dir", tmp_path])]
    for table in tables[1:]:  # the cached pieces keep their rounds
        assert [r["rows"] for r in table] == [N0, N1]
        for streamed, in_memory in zip(table, tables[0]):
            assert streamed["ess"] == pytest.approx(in_memory["ess"], rel=1e-9)
    code, out, err = _cli("fit", tmp_path / "logs.parquet", "--policy", "softmax",
                          "--logger-policies", paths[0])
    assert code == 2 and "needs --logger-column" in err and len(err.strip().splitlines()) == 1


def test_the_logger_rules_are_typed(rounds, tmp_path):
    from ipower_cvx import ParameterError

    sim, p0, p1, _ = rounds
    frame = _log(sim, p0, p1, 0)
    with pytest.raises(LogValidationError, match="column 'turn': logger column is missing"):
        LoggedData.from_frame(frame, logger_column="turn")
    with pytest.raises(LogValidationError, match="must be a round number >= 0"):
        LoggedData.from_frame(frame.assign(round=frame["round"] - 1), logger_column="round")
    with pytest.raises(LogValidationError, match="leak the outcome"):
        LoggedData.from_frame(frame, features=["x_0", "round"], logger_column="round")
    paths = _save(tmp_path, p0, p1)
    with pytest.raises(ParameterError, match="FILE, FILE@epsilon=E or FILE@greedy"):
        load_loggers([paths[0] + "@x"])
    narrow = SoftmaxPolicy(np.zeros((5, 3)), features=["x_0", "x_1"], n_actions=5)
    narrow.save(tmp_path / "narrow.json")
    data = LoggedData.from_frame(frame, logger_column="round")
    with pytest.raises(ParameterError, match="takes the features"):
        pooled(data, load_loggers([paths[0], str(tmp_path / "narrow.json")]))


@pytest.mark.parametrize("back_end", ["stream", "dask"])
def test_pooling_streamed_and_on_dask_is_the_in_memory_pooling(rounds, tmp_path, back_end,
                                                              request):
    """The mixture's counts come from the whole log (a counting pass), each piece is weighed
    against it: the fit and its estimates equal the in-memory ones, and a wrong logger is the
    same line, counted over every piece."""
    from ipower_cvx import IPower
    from ipower_cvx.datapass import open_source
    from ipower_cvx.pooling import Pool

    if back_end == "dask":
        pytest.importorskip("distributed")
    sim, p0, p1, _ = rounds
    frame = _log(sim, p0, p1, 0)
    frame.to_parquet(tmp_path / "logs.parquet", index=False, row_group_size=250)
    paths = _save(tmp_path, p0, p1)
    where = ({"stream": True, "batch_rows": 250} if back_end == "stream"
             else {"scheduler": request.getfixturevalue("dask_scheduler")})
    pool = Pool("round", load_loggers(paths), tuple(paths))
    source = open_source(tmp_path / "logs.parquet", pool=pool, **where)
    try:
        in_memory = pooled(LoggedData.from_frame(frame, logger_column="round"),
                           load_loggers(paths), "round", paths)
        fits = [IPower(policy="softmax", iterations=2).fit(data) for data in (source, in_memory)]
        np.testing.assert_allclose(fits[0].policy_.theta, fits[1].policy_.theta, rtol=1e-9,
                                   atol=1e-12)
        assert fits[0].estimate_.ips == pytest.approx(fits[1].estimate_.ips, rel=1e-12)
    finally:
        source.close()
    swapped = Pool("round", load_loggers(paths[::-1]), tuple(paths[::-1]))
    with pytest.raises(LogValidationError) as piecewise:
        open_source(tmp_path / "logs.parquet", pool=swapped, **where).close()
    with pytest.raises(LogValidationError) as whole:
        pooled(LoggedData.from_frame(frame, logger_column="round"), swapped.loggers, "round",
               swapped.names)
    assert str(piecewise.value) == str(whole.value)


def test_a_rollout_logs_mixture_is_over_whole_trajectories(rounds, tmp_path):
    """Rollouts of two steps, each logged by its round's policy: q_i = sum_j (n_j / N)
    prod_t pi_j(a_it | x_it), with n_j counting rollouts; streamed, one line."""
    from ipower_cvx import IPower

    sim, p0, p1, target = rounds
    frame = _log(sim, p0, p1, 5)
    frame = frame.assign(rollout=np.arange(len(frame)) // 2, step=np.arange(len(frame)) % 2)
    paths = _save(tmp_path, p0, p1)
    data = pooled(LoggedData.from_frame(frame, logger_column="round"), load_loggers(paths))
    X, a = frame[list(p0.features)].to_numpy(), frame["action"].to_numpy()
    rows = np.arange(len(a))
    per_step = [_softmax(p.theta, X)[rows, a] for p in (p0, p1)]
    trajectory = [v.reshape(-1, 2).prod(axis=1) for v in per_step]
    n0, n1 = N0 // 2, N1 // 2
    q = (n0 * trajectory[0] + n1 * trajectory[1]) / (n0 + n1)
    np.testing.assert_allclose(np.exp(data.logging_loglik), q, rtol=1e-10)
    held = data.select(data.rounds == 1)  # a part keeps its rollouts' mixture
    np.testing.assert_allclose(np.exp(held.logging_loglik), q[n0:], rtol=1e-10)
    w = target.log_prob(target.design(data.features), data.actions)
    ips = np.mean(np.exp(data.rollout_sum(w) - np.log(q)) * data.returns)
    assert evaluate(target, data)[0].ips == pytest.approx(ips, rel=1e-10)
    assert np.isfinite(IPower(policy="softmax", iterations=2).fit(data).estimate_.ips)


@pytest.mark.parametrize("back_end", ["stream", "dask"])
def test_a_rollout_logs_mixture_streamed_and_on_dask_is_the_in_memory_one(rounds, tmp_path,
                                                                           back_end, request):
    """Rollouts of three steps, split across pieces and shuffled: each piece sums its steps'
    log pi_j, the driver adds them up per rollout and mixes them; the fit, its held-out part
    and the round table equal the in-memory ones, and a rollout whose round changes between
    pieces, or a wrong logger, is the in-memory line."""
    from ipower_cvx import IPower
    from ipower_cvx.datapass import open_source
    from ipower_cvx.pooling import Pool

    if back_end == "dask":
        pytest.importorskip("distributed")
    sim, p0, p1, target = rounds
    frame = _log(sim, p0, p1, 6).iloc[:1197]
    frame = frame.assign(rollout=np.arange(len(frame)) // 3, step=np.arange(len(frame)) % 3)
    frame = frame.sample(frac=1.0, random_state=0).reset_index(drop=True)
    frame["held"] = frame["rollout"] % 4 == 0
    frame.to_parquet(tmp_path / "rollouts.parquet", index=False, row_group_size=128)
    paths = _save(tmp_path, p0, p1)
    where = ({"stream": True, "batch_rows": 128} if back_end == "stream"
             else {"scheduler": request.getfixturevalue("dask_scheduler")})
    data = pooled(LoggedData.from_frame(frame, logger_column="round", holdout_column="held"),
                  load_loggers(paths), "round", paths)
    for loggers in (paths, []):
        source = open_source(tmp_path / "rollouts.parquet", holdout_column="held",
                             pool=Pool("round", load_loggers(loggers), tuple(loggers)), **where)
        try:
            if loggers:
                np.testing.assert_allclose(source.totals.logging_loglik, data.logging_loglik,
                                           rtol=1e-12)
                opts = dict(policy="softmax", iterations=2, holdout_column="held")
                fits = [IPower(**opts).fit(d) for d in (source, data)]
                np.testing.assert_allclose(fits[0].policy_.theta, fits[1].policy_.theta,
                                           rtol=1e-8, atol=1e-11)
                assert fits[0].holdout_estimate_.ips == pytest.approx(
                    fits[1].holdout_estimate_.ips, rel=1e-10)
            own = data if loggers else LoggedData.from_frame(frame, logger_column="round")
            table = source.round_table(target)
            assert [r["rows"] for r in table] == [N0 // 3, (N1 - 3) // 3]
            for got, expected in zip(table, round_table(own, target)):
                assert got["ess"] == pytest.approx(expected["ess"], rel=1e-10)
        finally:
            source.close()
    moved = frame.copy()
    moved.loc[moved["rollout"] == 7, "round"] = [0, 1, 1]
    moved.to_parquet(tmp_path / "moved.parquet", index=False, row_group_size=128)
    swapped = Pool("round", load_loggers(paths[::-1]), tuple(paths[::-1]))
    for logs, pool in ((tmp_path / "moved.parquet", Pool("round", (), ())),
                       (tmp_path / "rollouts.parquet", swapped)):
        with pytest.raises(LogValidationError) as piecewise:
            open_source(logs, pool=pool, **where).close()
        with pytest.raises(LogValidationError) as whole:
            open_source(logs, pool=pool).close()
        assert str(piecewise.value) == str(whole.value)


def test_a_round_with_a_logger_but_no_rows_has_no_share(rounds, tmp_path):
    """Found in review: a third logger for a round with no rows broke the mixture's shapes."""
    sim, p0, p1, _ = rounds
    frame = _log(sim, p0, p1, 0)
    paths = _save(tmp_path, p0, p1)
    data = LoggedData.from_frame(frame, logger_column="round")
    two = pooled(data, load_loggers(paths))
    three = pooled(data, load_loggers([*paths, paths[1]]))
    np.testing.assert_allclose(three.log_propensities, two.log_propensities, rtol=1e-12)
