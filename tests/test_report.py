"""The review before deploying: what plot draws is what the fit chose among (ipower_cvx.plot),
and the HTML report (ipower_cvx.report) holds the fit's own numbers, decodable figures, and
renders in a real headless browser."""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import subprocess
from contextlib import redirect_stderr, redirect_stdout
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ipower_cvx import cli

pytest.importorskip("matplotlib")
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.image  # noqa: E402

SAMPLE = Path(__file__).resolve().parent.parent / "data_samples" / "bandit_logs.parquet"
#: the issue's run: the greedy form of iterate 1 is chosen on held-out data
AUTO = ["--policy", "softmax", "--iterations", 4, "--cv", 0.99, "--cap", 20, "--holdout", 0.5,
        "--select", "holdout", "--deploy", "auto", "--seed", 3]


def _cli(*argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stderr(err), redirect_stdout(out):
        code = cli.main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def auto_fit(tmp_path_factory):
    """The fit with --deploy auto, its --json, its history and its report."""
    folder = tmp_path_factory.mktemp("auto")
    code, out, err = _cli("fit", SAMPLE, *AUTO, "--out", folder / "p.json", "--json",
                          "--report", folder / "report.html")
    assert code == 0, err
    return folder, json.loads(out), pd.read_csv(folder / "p.history.csv")


def test_the_plot_draws_every_candidate_form_and_marks_the_chosen_one(auto_fit):
    from ipower_cvx.plot import plot_history, read_history

    folder, payload, _ = auto_fit
    history = read_history(folder / "p.history.csv")
    assert payload["deployed"] == "greedy"  # the case where the old figure misled
    ax = plot_history(history)
    drawn = {line.get_label(): line for line in ax.get_lines()}
    for column, label in [("ips", "train IPS (weights capped)"),
                          ("holdout_ips", "held-out IPS (uncapped)"),
                          ("holdout_greedy_ips", "held-out IPS of the argmax form (uncapped)")]:
        np.testing.assert_array_equal(drawn[label].get_xdata(), history["iteration"])
        np.testing.assert_array_equal(drawn[label].get_ydata(), history[column])
    # the logging policy's value on each part: the line the iterates are compared with
    for label, key in (("logging policy (train)", "logging"),
                       ("logging policy (held out)", "holdout_logging")):
        assert set(drawn[label].get_ydata()) == {payload["estimates"][key]["ips"]}
    k = payload["selected_iteration"]
    marker = drawn[f"selected: iterate {k}, greedy form"]
    # at the chosen form's own held-out value: the fit's reported estimate of what it deploys
    assert marker.get_xdata()[0] == k
    assert marker.get_ydata()[0] == pytest.approx(payload["estimates"]["holdout_new"]["ips"],
                                                  rel=1e-12)
    ess = ax.figure.axes[1]
    assert ess.get_ylim()[0] == 0.0
    np.testing.assert_array_equal(ess.get_lines()[0].get_ydata(), history["ess"])


def test_from_python_the_settings_chosen_are_those_away_from_their_defaults():
    from ipower_cvx import IPower, LoggedData
    from ipower_cvx.report import fit_review

    data = LoggedData.from_parquet(SAMPLE)
    opt = IPower("softmax", iterations=2, l2=0.01, cap=None).fit(data)
    review = fit_review(opt, "bandit_logs.parquet", data)
    # the policy "softmax" is the default, so it is among the others
    assert review.chosen == {"logs": "bandit_logs.parquet", "iterations": 2, "cap": None,
                             "l2": 0.01}
    assert "compress" in review.others and "iterations" not in review.others
    line = dict(review.decision)["gain over the logging policy"]
    assert "training rollouts, uncapped" in line and "optimistic" in line


def test_a_budget_adds_a_cost_panel_with_b(tmp_path):
    from ipower_cvx.plot import plot_history

    logs = Path(__file__).resolve().parent.parent / "data_samples" / "auction_logs.parquet"
    code, out, err = _cli("fit", logs, "--policy", "gaussian", "--iterations", 2,
                          "--budget-ratio", 0.9, "--json", "--report", tmp_path / "r.html")
    assert code == 0, err
    payload = json.loads(out)
    history = pd.DataFrame(payload["history"])
    ax = plot_history(history)
    cost = ax.figure.axes[2]
    lines = {line.get_label(): line for line in cost.get_lines()}
    np.testing.assert_array_equal(lines["train cost estimate (uncapped)"].get_ydata(),
                                  history["cost"])
    level = payload["estimates"]["budget"]
    assert lines[f"budget B = {level:.4g}"].get_ydata()[0] == pytest.approx(level)
    assert "<h2>Budget</h2>" in (tmp_path / "r.html").read_text()


class _Page(HTMLParser):
    """The report's images and the cells of its tables, row by row."""

    def __init__(self):
        super().__init__()
        self.images, self.tables, self._cell = [], [], None

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "img":
            self.images.append(attrs["src"])
        elif tag == "table":
            self.tables.append([])
        elif tag == "tr":
            self.tables[-1].append([])
        elif tag in ("td", "th"):
            self._cell = ""

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data

    def handle_endtag(self, tag):
        if tag in ("td", "th"):
            self.tables[-1][-1].append(self._cell.strip())
            self._cell = None


def _estimates(page) -> tuple[list, dict]:
    from ipower_cvx.report import ESTIMATE_COLUMNS

    table = next(t for t in page.tables if t[0] and "IPS" in t[0])
    keys = {header: key for key, header in ESTIMATE_COLUMNS.items()}
    return [keys[h] for h in table[0][1:]], {row[0]: row[1:] for row in table[1:]}


def _decision(page) -> dict:
    return next({row[0]: row[1] for row in t} for t in page.tables
                if any(row and row[0] == "gain over the logging policy" for row in t))


def _paired_gain(policy_file, held) -> tuple[float, float, float, int]:
    """The argmax policy's gain over the logger on the rollouts ``held`` marks, from the
    policy file's theta and the log's columns alone, with scipy's t quantile."""
    from scipy import stats

    spec = json.loads(Path(policy_file).read_text())
    log = pd.read_parquet(SAMPLE)
    design = np.column_stack([log[spec["features"]].to_numpy(), np.ones(len(log))])
    chosen = np.argmax(design @ np.array(spec["theta"]).T, axis=1)  # theta: (K, d + 1)
    assert spec["deploy"] == "greedy"
    w = (log["action"].to_numpy() == chosen) / log["propensity"].to_numpy()
    d = (log["reward"].to_numpy() * (w - 1))[held]
    half = stats.t.ppf(0.975, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size)
    return d.mean(), d.mean() - half, d.mean() + half, d.size


def _held_out_rows(fraction: float, seed: int) -> np.ndarray:
    from ipower_cvx.split import SELECTION, Split

    rows = len(pd.read_parquet(SAMPLE, columns=["action"]))
    return Split(holdout=fraction, seed=seed).parts(np.arange(rows)) == SELECTION


def test_the_report_opens_with_the_decision_and_holds_the_fits_numbers(auto_fit):
    from ipower_cvx.report import GREEDY_ROWS, number

    folder, payload, _ = auto_fit
    page = _Page()
    page.feed((folder / "report.html").read_text())
    assert len(page.images) == 3  # the history, the actions, the weights
    for src in page.images:
        assert src.startswith("data:image/png;base64,")  # embedded: nothing fetched
        image = matplotlib.image.imread(io.BytesIO(base64.b64decode(src.split(",", 1)[1])))
        assert image.shape[0] > 50 and image.shape[1] > 50 and image.std() > 0
    # the decision comes first: the gain on the held-out rollouts with its paired interval
    assert page.tables[0][0][0] == "learned"
    decision = _decision(page)
    gain, low, high, n = _paired_gain(folder / "p.json", _held_out_rows(0.5, 3))
    assert n == payload["estimates"]["holdout_new"]["n_rollouts"]
    assert decision["gain over the logging policy"].startswith(
        f"+{number(gain)} [+{number(low)}, +{number(high)}] on {n} held-out rollouts")
    assert "optimistic" in decision["gain over the logging policy"]  # chosen on them
    assert decision["deployed form"].startswith("greedy")
    # the estimates at 4 significant digits, the argmax form deployed shown once
    header, rows = _estimates(page)
    assert len(rows) == 4 and not any("its argmax form" in name for name in rows)
    shown = 0
    for key in ("logging", "new", "holdout_logging", "holdout_new"):
        for column, cell in zip(header, rows[GREEDY_ROWS[key]]):
            assert cell == number(payload["estimates"][key][column]), (key, column)
            assert len(cell.replace(".", "").lstrip("0")) <= 4
            shown += 1
    assert shown == 4 * 7
    # the settings typed come first; the path of the log is not the page's opening
    html_text = (folder / "report.html").read_text()
    assert html_text.index("Decision") < html_text.index("<h2>Settings")
    assert "<details>" in html_text and "compress" in html_text.split("<details>")[1]
    # the weights figure's summary is the held-out row's
    weights = next({row[0]: row[1] for row in t[1:]} for t in page.tables
                   if any(row and row[0] == "largest weight" for row in t))
    assert weights["ESS"] == number(payload["estimates"]["holdout_new"]["ess"])


def test_the_report_command_reviews_a_saved_policy_beside_the_logger(auto_fit, tmp_path):
    from ipower_cvx import LoggedData, evaluate, load_policy
    from ipower_cvx.report import number

    folder, payload, _ = auto_fit
    code, _, err = _cli("report", folder / "p.json", SAMPLE, "--out", tmp_path / "r.html",
                        "--history", folder / "p.history.csv", "--cap", 20)
    assert code == 0, err
    page = _Page()
    page.feed((tmp_path / "r.html").read_text())
    policy = load_policy(folder / "p.json")
    est = evaluate(policy, LoggedData.from_parquet(SAMPLE), 20.0)[0]
    header, rows = _estimates(page)
    logger, new = rows.values()
    assert new[:2] == [number(est.ips), number(est.ci_low)]
    assert logger[0] == number(pd.read_parquet(SAMPLE)["reward"].mean())  # weights 1
    assert len(page.images) == 3
    # --holdout F --seed S: the fit's held-out part, the fit's held-out numbers
    code, _, err = _cli("report", folder / "p.json", SAMPLE, "--out", tmp_path / "h.html",
                        "--holdout", 0.5, "--seed", 3)
    assert code == 0, err
    page = _Page()
    page.feed((tmp_path / "h.html").read_text())
    header, rows = _estimates(page)
    logger, new = rows.values()
    for cells, key in ((logger, "holdout_logging"), (new, "holdout_new")):
        assert cells == [number(payload["estimates"][key][c]) for c in header]
    gain, low, high, n = _paired_gain(folder / "p.json", _held_out_rows(0.5, 3))
    assert _decision(page)["gain over the logging policy"].startswith(
        f"+{number(gain)} [+{number(low)}, +{number(high)}] on {n} held-out rollouts")
    assert "train" not in (tmp_path / "h.html").read_text().split("<h2>History")[0]
    code, _, err = _cli("report", folder / "p.json", SAMPLE, "--out", tmp_path / "no" / "r.html")
    assert code == 2 and len(err.strip().splitlines()) == 1
    code, _, err = _cli("report", folder / "p.json", SAMPLE, "--out", tmp_path / "x.html",
                        "--holdout", 1.5)
    assert code == 2 and "--holdout" in err and len(err.strip().splitlines()) == 1


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def test_the_report_renders_in_headless_chromium(auto_fit, tmp_path):
    if CHROMIUM is None:  # CI installs it (.ci/run): there a missing browser is a failure
        message = "Chromium is not installed (.ci/run installs Debian's chromium package)"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    folder, _, _ = auto_fit
    shot = tmp_path / "report.png"
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={tmp_path / 'profile'}", "--hide-scrollbars",
             "--window-size=1100,2400", f"--screenshot={shot}"]
    done = subprocess.run([CHROMIUM, *flags, (folder / "report.html").as_uri()],
                          capture_output=True, text=True, timeout=180)
    assert shot.exists(), done.stderr[-2000:]
    image = matplotlib.image.imread(shot)
    assert image.shape[:2] == (2400, 1100)
    # not blank: the text and figures make many distinct pixels, and some of them dark
    grey = image[..., :3].mean(axis=2)
    assert grey.std() > 0.05 and (grey < 0.3).mean() > 0.002


def test_the_report_shows_dr_and_the_gates_verdict_as_the_json_does(tmp_path):
    from ipower_cvx.report import GATE_FIELDS, ROWS, number

    code, out, err = _cli("fit", SAMPLE, "--policy", "softmax", "--iterations", 2, "--holdout",
                          0.5, "--safety", 0.05, "--reward-model", "ridge", "--json",
                          "--out", tmp_path / "p.json", "--report", tmp_path / "r.html")
    assert code == 0, err  # the gate passes on the sample
    payload = json.loads(out)
    page = _Page()
    page.feed((tmp_path / "r.html").read_text())
    header, rows = _estimates(page)
    cells = dict(zip(header, rows[ROWS["new"]]))
    assert cells["dr"] == number(payload["estimates"]["new"]["dr"])
    gate = next({row[0]: row[1] for row in t[1:]} for t in page.tables
                if any(row and row[0] == "passed" for row in t))
    assert gate["passed"] == "True" and payload["gate"]["passed"] is True
    for key, name in GATE_FIELDS.items():
        assert gate[name] == number(payload["gate"][key]), key
    assert _decision(page)["safety gate"].startswith("passed: ")
    assert "optimistic" not in _decision(page)["gain over the logging policy"]  # select last


def test_the_settings_show_how_the_command_line_read_the_log(tmp_path):
    """The categorical columns the command line named reach the estimator (one way in), so
    the report's settings hold them, not the table's empty default."""
    frame = pd.read_parquet(SAMPLE)
    frame["segment"] = np.where(frame["x_0"] > 0, "high", "low")
    frame.to_parquet(tmp_path / "logs.parquet")
    code, _, err = _cli("fit", tmp_path / "logs.parquet", "--policy", "softmax",
                        "--iterations", 1, "--categorical", "segment", "--report",
                        tmp_path / "r.html")
    assert code == 0, err
    page = (tmp_path / "r.html").read_text()
    chosen = page.split("<h2>Settings</h2>")[1].split("<details>")[0]
    assert "<b>categorical</b> [&#x27;segment&#x27;]" in chosen and "categorical</b> ()" not in page
