"""Smoke runs of the demo and every experiment at tiny sizes: metrics, figures, run folders."""
import json
import math
import runpy
import sys
from pathlib import Path

import pytest

from afrjax.cli import main

ROOT = Path(__file__).resolve().parents[1]
TINY = ["identify.generations=20", "identify.population_size=16", "identify.n_seeds=2",
        "identify.polish_steps=10", "identify.progress=false", "scenarios.identification.n_sets=8",
        "scenarios.identification.set_cycles=16", "scenarios.ivct_steps.step_cycles=16",
        "scenarios.sensor_step.segment_cycles=12"]
EXPERIMENTS = {
    "fig4_airflow_fit": ["experiment.airflow_cycles=8", "experiment.airflow_points_deg=[140,170,200,230,250]"],
    "table2_identification": [],
    "fig5_estimation": [],
    "discretisation_identifiability": [],
    "noise_sweep": ["plant=engine", "experiment.noise_stds=[0,0.02]", "experiment.time_constants_s=[0.03,0.08]"],
    "balancing": ["control.n_cycles=40", "control.n_seeds=2", "control.tune_steps=2", "control.tune_cycles=20",
                  "control.tune_engines=2", "control.tap_cycles=40", "control.diagnosis.n_engines=8",
                  "control.diagnosis.n_cycles=20", "control.diagnosis.window_cycles=10"],
}


def run_script(name, args, monkeypatch, tmp_path):
    path = ROOT / "experiments" / f"{name}.py"
    if not path.exists():
        pytest.skip(f"{path.name} not in this tree")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", [str(path), *args])
    with pytest.raises(SystemExit) as info:
        runpy.run_path(str(path), run_name="__main__")
    return info.value.code


@pytest.mark.parametrize("name", sorted(EXPERIMENTS))
def test_experiment_writes_metrics_and_figures(name, monkeypatch, tmp_path, capsys):
    args = [*TINY, *EXPERIMENTS[name], "seed=5"]
    assert run_script(name, args, monkeypatch, tmp_path) == 0
    runs = list((tmp_path / "runs").iterdir())
    assert len(runs) == 1 and runs[0].name.startswith(name + "-")
    metrics = json.loads((runs[0] / "metrics.json").read_text())
    assert metrics["experiment"] == name and math.isfinite(metrics["wall_s"])
    assert list(runs[0].glob("*.png")), "no figure written"
    config = (runs[0] / "config.yaml").read_text()
    assert "seed: 5" in config and "# override: seed=5" in config  # overrides reach the saved config


def test_second_run_never_touches_the_first(monkeypatch, tmp_path):
    args = [*TINY, *EXPERIMENTS["fig4_airflow_fit"]]
    assert run_script("fig4_airflow_fit", args, monkeypatch, tmp_path) == 0
    first = next((tmp_path / "runs").iterdir())
    before = {p.name: p.read_bytes() for p in first.iterdir()}
    assert run_script("fig4_airflow_fit", args + ["seed=9"], monkeypatch, tmp_path) == 0
    runs = sorted((tmp_path / "runs").iterdir())
    assert len(runs) == 2
    assert {p.name: p.read_bytes() for p in first.iterdir()} == before


def test_bad_override_fails_in_one_line(monkeypatch, tmp_path, capsys):
    assert run_script("noise_sweep", ["experiment.nope=1"], monkeypatch, tmp_path) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "nope" in err and "Traceback" not in err
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


def test_demo_metrics_hold_identified_parameters_errors_and_timings(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), *TINY]) == 0
    text = capsys.readouterr().out
    assert "paper DE" in text and "augmented" in text
    m = json.loads((out / "metrics.json").read_text())
    assert len(m["identified"]["c"]) == 4 and len(m["identified"]["K"]) == 4
    assert abs(sum(m["identified"]["c"]) - 1) < 1e-9
    for kind in ("paper", "augmented"):
        assert 0 <= m["errors"][kind]["steady_max"] < 1
    assert m["errors"]["augmented"]["steady_max_vs_window_mean"] < m["errors"]["paper"]["steady_max_vs_window_mean"]
    # the command's wall time covers every step it timed
    steps = {k: v for k, v in m["timings_s"].items() if k != "total_s"}
    assert "identify K and c (DE + polish)" in steps and m["timings_s"]["total_s"] >= sum(steps.values())
    for f in ("config.yaml", "params.json", "sensor_params.json", "fig5_estimation.png"):
        assert (out / f).exists()
    assert "plant: engine" in (out / "config.yaml").read_text()
    # a second demo into the same folder is refused, the first untouched
    before = (out / "metrics.json").read_bytes()
    assert main(["demo", "--out", str(out), *TINY]) == 2
    assert (out / "metrics.json").read_bytes() == before
