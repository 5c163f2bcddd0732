"""The README's Python example runs as written, so the docs cannot drift."""

from __future__ import annotations

import os
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _run_section(title: str, tmp_path: Path):
    """The first bash block of the README's section ``title``, as written, in a fresh folder
    that sees the samples: (the section's text, the finished process)."""
    import subprocess

    section = (ROOT / "README.md").read_text().split(f"## {title}", 1)[1]
    commands = re.search(r"```bash\n(.*?)```", section, flags=re.S).group(1)
    (tmp_path / "data_samples").symlink_to(ROOT / "data_samples")
    done = subprocess.run(["bash", "-e", "-c", commands], cwd=tmp_path, capture_output=True,
                          text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    return section, done


def test_readme_python_example(tmp_path, monkeypatch):
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks
    # run from a copy of the sample's folder layout, so the example's relative paths hold
    (tmp_path / "data_samples").symlink_to(ROOT / "data_samples")
    monkeypatch.chdir(tmp_path)
    for block in blocks:
        exec(compile(block, "README.md", "exec"), {})
    assert os.path.exists("policy.json")


def test_readme_opens_with_the_two_commands():
    text = (ROOT / "README.md").read_text()
    first = re.search(r"```bash\n(.*?)```", text, flags=re.S).group(1).strip().splitlines()
    assert len(first) == 2
    assert "ipower-cvx fit data_samples/" in first[0] and "pytest" in first[1]


def test_the_readme_round_runs_and_its_true_values_hold(tmp_path):
    """The "From logs to deployment and back" commands, as written, in a fresh folder; then
    the true values the README gives for the policies they wrote, from the simulator."""
    from ipower_cvx import load_policy
    from ipower_cvx.simulators.bandit import SAMPLE, BanditSimulator

    section, done = _run_section("From logs to deployment and back", tmp_path)
    assert "round 1: 3000 rows" in done.stderr
    sim = BanditSimulator(SAMPLE["family"], SAMPLE["n_features"], SAMPLE["n_actions"],
                          SAMPLE["n_contexts"], seed=SAMPLE["seed"])
    values = [round(sim.true_value(load_policy(tmp_path / f"round{r}.json")), 3)
              for r in (0, 1, 2)]
    claim = re.search(r"the logging policy ([0-9.]+), round1.json ([0-9.]+), round2.json\s+"
                      r"([0-9.]+)", section)
    assert values == [float(v) for v in claim.groups()]


def test_the_readme_categorical_example_runs_and_its_true_values_hold(tmp_path):
    """The "Categorical columns" commands, as written, in a fresh folder; the true values the
    README gives, from the simulator; the decisions carry the segment through."""
    import pandas as pd

    from ipower_cvx import load_policy
    from ipower_cvx.simulators.bandit import SAMPLE, BanditSimulator

    section, _ = _run_section("Categorical columns", tmp_path)
    sim = BanditSimulator(SAMPLE["family"], SAMPLE["n_features"], SAMPLE["n_actions"],
                          SAMPLE["n_contexts"], seed=SAMPLE["seed"], n_segments=8)
    values = [round(sim.true_value(p), 3) for p in (
        sim.logging_policy, load_policy(tmp_path / "numeric.json"),
        load_policy(tmp_path / "segments.json"))]
    claim = re.search(r"the logging policy ([0-9.]+), numeric.json ([0-9.]+),\s+"
                      r"segments.json ([0-9]\.[0-9]+)", section)
    assert values == [float(v) for v in claim.groups()]
    decisions = pd.read_parquet(tmp_path / "decisions.parquet")
    assert len(decisions) == 1000 and decisions["segment"].nunique() == 8


def test_the_readme_production_example_runs_and_its_true_values_hold(tmp_path):
    """The "Improving a production policy" commands, as written, in a fresh folder; the true
    value and cost the README gives for the modifier they wrote, from the simulator."""
    import pandas as pd

    from ipower_cvx import load_policy
    from ipower_cvx.simulators.auction import PRODUCTION_SAMPLE, ProductionBidder

    section, _ = _run_section("Improving a production policy", tmp_path)
    world = ProductionBidder(seed=PRODUCTION_SAMPLE["seed"])
    fresh = world.contexts(200_000, seed=0)
    value0, cost0 = world.production_truth(fresh)
    value, cost = world.truth(load_policy(tmp_path / "modifier.json"), fresh)
    claim = re.search(r"true value per\s+impression is ([+-][0-9.]+)% and its true cost "
                      r"([+-][0-9.]+)%", section)
    assert [round(100 * (value / value0 - 1), 1), round(100 * (cost / cost0 - 1), 1)] == [
        float(v) for v in claim.groups()]
    assert (pd.read_parquet(tmp_path / "bids.parquet")["action"] > 0).all()
