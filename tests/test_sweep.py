"""Parameter studies (coflex.sweep): the specification, and a small study on a Dask
LocalCluster with two worker processes, checked row by row against ``coflex run``."""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import pytest

from coflex.sweep import (
    METRICS,
    NOMINAL_PAYLOAD_MASS,
    PARAMETERS,
    SpecError,
    StudySpec,
    load_spec,
    read_results,
    report,
    run_study,
)

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"

# a small study: three controllers, one other mu, a coarse sample period with the first (derivative)
# estimator and torques up to 10 kN m (the plant fails after about 0.3 s: diverged), and a task
# whose 2 ms communication step exceeds its 1 ms sample period (the controller FMU refuses its
# first step: recorded as failed), and one whose torques are held at 0.3 N m (saturated, the
# adaptation drives m_hat to its bound: it goes the whole way but ran away)
SMALL = """
name = "ci"
save_tables = true
metrics = ["rms_position_error_mm", "max_position_error_mm", "rms_orientation_error_mrad", "peak_torque_nm",
           "residual_strain_rms", "final_a_hat"]

[settings]
stop_time = 1.5

[[sweeps]]
name = "modes"
[sweeps.parameters]
mode = ["pd", "fixed", "adaptive"]

[[sweeps]]
name = "mu"
[sweeps.parameters]
mu = 0.7

[[sweeps]]
name = "coarse"
[sweeps.parameters]
sample_period = 0.03
estimator = "derivative"
torque_limit = 1e4

[[sweeps]]
name = "starved"
[sweeps.parameters]
torque_limit = 0.3

[[sweeps]]
name = "bad"
[sweeps.parameters]
sample_period = 0.001
step = 0.002

[[report]]
file = "ci.png"
x = "mu"
metrics = ["rms_position_error_mm"]
group = "mode"
"""


def spec_of(text: str) -> StudySpec:
    import tomllib

    return StudySpec.from_dict(tomllib.loads(text))


# -- the specification ----------------------------------------------------------------------
def test_example_study_expands_to_payload_grid_and_load_shares():
    spec = load_spec(EXAMPLES / "sweep_payload_and_load_share.toml")
    tasks = spec.tasks()
    payload = [t for t in tasks if t.sweep == "payload"]
    assert all(t.values["sample_period"] == 0.001 for t in tasks if t.sweep.endswith("_1ms"))
    shares = [t for t in tasks if t.sweep == "load_share"]
    assert len(payload) == 12 * 3 and len(shares) == 9 and len(tasks) == 36 + 12 + 9 + 9
    assert {t.values["mode"] for t in payload} == {"pd", "fixed", "adaptive"}
    assert sorted({t.values["payload_mass"] for t in payload})[::11] == [5.0, 60.0]
    assert [t.values["load_share"] for t in shares] == [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]
    assert all(t.values["mode"] == "adaptive" and t.values["payload_mass"] == NOMINAL_PAYLOAD_MASS for t in shares)
    assert len({t.id for t in tasks}) == len(tasks)
    assert {f.file for f in spec.figures} == {"sweep_payload_mass.png", "sweep_load_share.png"}


def test_payload_mass_in_kg_sets_the_plants_scale_from_the_testbed_mass():
    from coflex.plant import testbed

    assert NOMINAL_PAYLOAD_MASS == testbed.PAYLOAD_MASS
    spec = spec_of('name = "m"\n[parameters]\npayload_mass = [31.4]\n')
    task = spec.tasks()[0]
    assert task.values["payload_mass_scale"] == 31.4 / testbed.PAYLOAD_MASS
    assert task.fmu_parameters()["Plant"]["payload_mass_scale"] == 31.4 / testbed.PAYLOAD_MASS
    scaled = spec_of('name = "m"\n[parameters]\npayload_mass_scale = [2.0]\n').tasks()[0]
    assert scaled.values["payload_mass"] == 2.0 * testbed.PAYLOAD_MASS


def test_defaults_follow_coflex_run_and_the_fmus():
    from coflex.fmus import controller_fmu, plant_fmu

    from coflex.run import RunSettings, component_parameters

    task = spec_of('name = "d"\nscenario = "fixed"\n[parameters]\nomega_c = [5.0]\n').tasks()[0]
    expected = component_parameters("fixed", RunSettings(omega_c=5.0))
    parameters = task.fmu_parameters()
    for component, values in expected.items():
        assert {k: parameters[component][k] for k in values} == values
    assert task.values["stop_time"] == RunSettings().stop_time and task.values["step"] == RunSettings().step
    run_defaults = component_parameters("fixed", RunSettings())  # coflex run's, then the FMUs' own
    for name, p in PARAMETERS.items():
        table = {"Plant": plant_fmu.PARAMETERS, "Controller": controller_fmu.PARAMETERS}.get(p.target)
        if table is not None and p.default is not None:
            default = run_defaults[p.target].get(p.fmu_name, table[p.fmu_name][0])
            assert p.default == default, name


def test_grid_forms_and_seeded_random_samples():
    spec = spec_of("""
name = "g"
[[sweeps]]
name = "grid"
[sweeps.parameters]
omega_c = { start = 2.0, stop = 6.0, num = 3 }
load_share = { start = 0.1, stop = 0.3, step = 0.1 }
[[sweeps]]
name = "random"
samples = 4
seed = 7
[sweeps.parameters]
mode = ["fixed", "adaptive"]
mu = { uniform = [0.5, 0.9] }
omega_c = { log_uniform = [1.0, 10.0] }
modes_per_beam = { integers = [1, 3] }
""")
    tasks = spec.tasks()
    grid = [(t.values["omega_c"], t.values["load_share"]) for t in tasks if t.sweep == "grid"]
    assert grid == [(w, c) for w in (2.0, 4.0, 6.0) for c in (0.1, 0.2, 0.3)]
    random = [t for t in tasks if t.sweep == "random"]
    assert len(random) == 2 * 4
    again = [t for t in spec.tasks() if t.sweep == "random"]
    assert [t.values for t in random] == [t.values for t in again] and [t.id for t in random] == [t.id for t in again]
    first = [t.values for t in random if t.values["mode"] == "fixed"]
    second = [t.values for t in random if t.values["mode"] == "adaptive"]
    assert [{k: v for k, v in a.items() if k != "mode"} for a in first] == \
        [{k: v for k, v in b.items() if k != "mode"} for b in second]  # the same draws for each grid point
    assert all(0.5 <= v["mu"] <= 0.9 and 1.0 <= v["omega_c"] <= 10.0 and v["modes_per_beam"] in (1, 2, 3)
               for v in first)
    assert len({v["mu"] for v in first}) == 4


def test_yaml_and_toml_give_the_same_tasks(tmp_path):
    yaml_path = EXAMPLES / "sweep_random_gains.yaml"
    spec = load_spec(yaml_path)
    assert len(spec.tasks()) == spec.sweeps[0].samples
    toml = tmp_path / "same.toml"
    toml.write_text('name = "random_gains"\nscenario = "adaptive"\nmetrics = ["rms_position_error_mm", '
                    '"peak_torque_nm", "final_a_hat"]\n'
                    f'samples = {spec.sweeps[0].samples}\nseed = {spec.sweeps[0].seed}\n'
                    '[settings]\nstop_time = 22.0\n[parameters]\n'
                    'omega_c = { log_uniform = [2.0, 8.0] }\nmu = { uniform = [0.5, 0.95] }\n')
    assert [t.id for t in load_spec(toml).tasks()] == [t.id for t in spec.tasks()]


@pytest.mark.parametrize("text, expected", [
    ('name = "x"\nfoo = 1\n[parameters]\nmu = [0.5]', "unknown key 'foo'"),
    ('name = "x"\n[parameters]\nmass = [5]', "unknown parameter 'mass'"),
    ('name = "x"\n[parameters]\nmode = ["pd", "PID"]', "mode = 'PID': expected one of ('pd', 'fixed', 'adaptive')"),
    ('name = "x"\n[parameters]\nload_share = [0.5, 1.0]', "load_share = 1.0: must lie in (0, 1)"),
    ('name = "x"\n[parameters]\npayload_mass = [-5]', "payload_mass = -5.0 kg: must be a finite number > 0"),
    ('name = "x"\n[parameters]\nmodes_per_beam = [2.5]', "modes_per_beam = 2.5: expected int"),
    ('name = "x"\n[parameters]\nmu = [0.5, 0.5]', "values 0.5 given more than once"),
    ('name = "x"\n[parameters]\nmu = { uniform = [0.5, 0.9] }', "random parameters need samples"),
    ('name = "x"\n[parameters]\nmu = { between = [0.5, 0.9] }', "keys ['between'] are no form of values"),
    ('name = "x"\n[settings]\nmu = 0.5\n[parameters]\nmu = [0.6]', "['mu'] also in settings"),
    ('name = "x"\n[parameters]\npayload_mass = [5]\npayload_mass_scale = [1]', "payload_mass and payload_mass_scale"),
    ('name = "x"\nmetrics = ["rms_error"]\n[parameters]\nmu = [0.5]', "metric 'rms_error'"),
    ('name = "x"\nscenario = "pid"\n[parameters]\nmu = [0.5]', "scenario = 'pid'"),
    ('name = "x"\n[[report]]\nx = "mass"\nmetrics = ["rms_position_error_mm"]\n[parameters]\nmu = [0.5]',
     "report[0]: x = 'mass'"),
    ('name = "x"', "nothing to vary"),
    ('name = "x"\n[parameters]\nmu = { uniform = [0.5, 0.9] }\nsamples = 3', "samples is the sweep's, not a parameter"),
])
def test_bad_specs_name_the_problem_and_what_is_allowed(text, expected):
    with pytest.raises(SpecError) as error:
        spec_of(text)
    assert expected in str(error.value)


def test_every_problem_is_reported_at_once(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('name = "x"\nbar = 2\n[parameters]\nmu = [2.0]\nmode = ["p"]\n')
    with pytest.raises(SpecError) as error:
        load_spec(path)
    assert len(error.value.problems) == 3 and str(error.value).startswith(str(path))
    assert isinstance(error.value, ValueError)  # the CLI reports ValueErrors as usage errors (exit 2)


# -- a study on a LocalCluster ----------------------------------------------------------------
class _Records(logging.Handler):
    def __init__(self):
        super().__init__(logging.INFO)
        self.messages: list[str] = []

    def emit(self, record):
        self.messages.append(record.getMessage())


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    from coflex.fmus.build import build_fmus

    return build_fmus(tmp_path_factory.mktemp("sweep_fmus"))


@pytest.fixture(scope="module")
def study(tmp_path_factory, fmus):
    """The small study run through the scheduler of a LocalCluster with two single-threaded
    worker processes; the cluster is closed before the tests look, recording what its
    nannies say about the worker processes' ends."""
    import gc

    from distributed import Client, LocalCluster

    out = tmp_path_factory.mktemp("study")
    spec = spec_of(SMALL)
    records = _Records()
    nanny = logging.getLogger("distributed.nanny")
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    level = nanny.level
    nanny.setLevel(logging.INFO)
    nanny.addHandler(records)
    try:
        run = run_study(spec, out, scheduler=cluster.scheduler_address, fmus=fmus, progress=False)
        with Client(cluster) as client:
            collectors = client.run(gc.isenabled)
    finally:
        # Each nanny gets a minute to see its worker process out (dask's own close allows 4 s,
        # then kills: on a machine loaded by the vcan guest that is a timing, not a crash).
        for worker in list(cluster.workers.values()):
            cluster.sync(worker.close, timeout=60)
        cluster.close()
        nanny.removeHandler(records)
        nanny.setLevel(level)
    return {"spec": spec, "out": out, "run": run, "nanny": records.messages, "collectors": collectors,
            "rows": read_results(out / "results.parquet")}


def rows_by_sweep(table: dict) -> dict[str, dict]:
    """Rows by sweep name ("modes:<mode>" for the three of sweep "modes")."""
    rows = {}
    for i, sweep in enumerate(table["sweep"]):
        key = f"modes:{table['mode'][i]}" if sweep == "modes" else sweep
        rows[key] = {k: v[i] for k, v in table.items()}
    return rows


def test_every_task_has_a_row_with_its_outcome(study):
    rows = study["rows"]
    assert len(rows["task"]) == 7 and rows["index"] == list(range(7))
    assert study["run"].counts == {"completed": 4, "ran_away": 1, "diverged": 1, "failed": 1}
    by = rows_by_sweep(rows)
    for key in ("modes:pd", "modes:fixed", "modes:adaptive", "mu"):
        assert by[key]["status"] == "completed" and by[key]["error"] is None
        assert by[key]["simulated_time"] == pytest.approx(1.5) and by[key]["wall_time_s"] > 0
        assert math.isfinite(by[key]["rms_position_error_mm"])
    assert by["modes:fixed"]["final_a_hat_m"] == NOMINAL_PAYLOAD_MASS  # fixed: the nominal payload
    assert by["modes:pd"]["final_a_hat_m"] == 0.0
    assert len({by[k]["worker"] for k in by}) == 2  # both workers took tasks


def test_a_failed_task_is_recorded_with_its_error_and_no_metrics(study):
    failed = rows_by_sweep(study["rows"])["bad"]
    assert failed["status"] == "failed"
    assert "communication step 0.002 s exceeds the sample period 0.001 s" in failed["error"]
    assert failed["rms_position_error_mm"] is None and failed["simulated_time"] == 0.0
    csv = (study["out"] / "results.csv").read_text()
    assert csv.count("\n") == 8 and "exceeds the sample period" in csv


def test_a_task_that_went_the_whole_way_saturated_ran_away(study):
    starved = rows_by_sweep(study["rows"])["starved"]
    assert starved["status"] == "ran_away"
    assert starved["simulated_time"] == pytest.approx(1.5)
    assert starved["error"].startswith("ran away at ") and "m_hat at its bound 100" in starved["error"]
    assert starved["peak_torque_nm"] == pytest.approx(0.3)


def test_a_diverged_task_keeps_the_partial_runs_metrics(study):
    diverged = rows_by_sweep(study["rows"])["coarse"]
    assert diverged["status"] == "diverged"
    assert diverged["error"].startswith("Plant: doStep failed")
    assert 0.1 < diverged["simulated_time"] < 1.5
    assert math.isfinite(diverged["rms_position_error_mm"])


def test_workers_keep_the_garbage_collector_on_and_end_cleanly(study):
    assert list(study["collectors"].values()) == [True, True]  # gc.isenabled() in each worker
    assert [m for m in study["nanny"] if "Worker process" in m] == []  # no death by signal or status


def test_result_tables_are_written_by_the_workers_to_the_shared_folder(study):
    tables = study["out"] / "tables"
    for task, status in zip(study["rows"]["task"], study["rows"]["status"]):
        assert (tables / f"{task}.csv").exists()
        meta = json.loads((tables / f"{task}.json").read_text())
        assert meta["task"] == task and meta["status"] == status


@pytest.mark.parametrize("arguments, key", [
    ([], "modes:adaptive"),
    (["--mu", "0.7"], "mu"),
    (["--step", "0.03", "--estimator", "derivative", "--torque-limit", "1e4"], "coarse"),  # the partial run's
])
def test_a_tasks_metrics_equal_the_same_run_through_coflex_run(study, tmp_path, arguments, key):
    from coflex.cli import main

    main(["run", "--scenario", "adaptive", "--stop-time", "1.5", "--out", str(tmp_path), "--quiet", *arguments])
    alone = json.loads((tmp_path / "metrics.json").read_text())["testbed"]["adaptive"]  # a study's default
    row = rows_by_sweep(study["rows"])[key]
    assert row["simulated_time"] == alone["simulated_time"]
    assert (row["status"] == "completed") == alone["completed"]
    for name in ("rms_position_error_mm", "max_position_error_mm", "rms_orientation_error_mrad", "peak_torque_nm"):
        assert row[name] == alone[name], name
    for beam, value in alone["residual_strain_rms"].items():
        assert row[f"residual_strain_rms_{beam}"] == value
    assert [row[f"final_a_hat_{e}"] for e in ("m", "c_x", "c_y", "J_zz")] == alone["final_a_hat"]


def test_resume_skips_finished_tasks(study, fmus, tmp_path):
    import shutil

    out = tmp_path / "resumed"
    shutil.copytree(study["out"], out)
    again = run_study(study["spec"], out, fmus=fmus, progress=False)  # nothing left: no cluster started
    assert (again.executed, again.skipped) == (0, 7)
    assert read_results(out / "results.parquet") == study["rows"]

    journal = out / "journal.jsonl"
    lines = journal.read_text().splitlines()
    removed = {json.loads(lines[1])["task"], json.loads(lines[4])["task"]}
    journal.write_text("\n".join(line for k, line in enumerate(lines) if k not in (1, 4)) + '\n{"task": "cut of')
    resumed = run_study(study["spec"], out, workers=2, fmus=fmus, progress=False)  # a local cluster
    assert (resumed.executed, resumed.skipped) == (2, 5)
    before, after = study["rows"], read_results(out / "results.parquet")
    assert after["task"] == before["task"] and after["status"] == before["status"]
    for i, task in enumerate(before["task"]):
        same = task not in removed
        assert (after["worker"][i] == before["worker"][i] and after["wall_time_s"][i] == before["wall_time_s"][i]) \
            or not same, task
        for metric in ("rms_position_error_mm", "final_a_hat_m"):
            assert after[metric][i] == before[metric][i]  # deterministic, rerun or not

    retried = run_study(study["spec"], out, fmus=fmus, progress=False, retry_failed=True, workers=1)
    assert (retried.executed, retried.counts["failed"]) == (1, 1)


def test_report_plots_metrics_against_a_parameter(study):
    written = report(study["out"] / "results.parquet", study["spec"].figures)
    assert [p.name for p in written] == ["ci.png"] and written[0].stat().st_size > 10_000


def test_sweep_command_reports_and_refuses_bad_arguments(study, tmp_path, capsys):
    from coflex.sweep_commands import main

    spec = tmp_path / "ci.toml"
    spec.write_text(SMALL)
    assert main([str(spec), "--out", str(study["out"]), "--report", "--x", "mu", "--metric", "peak_torque_nm",
                 "--where", "mode=adaptive", "--figure", "mine.png"]) == 0
    assert (study["out"] / "mine.png").exists()
    with pytest.raises(SystemExit) as exit_:
        main([str(spec), "--out", str(tmp_path / "none"), "--report"])
    assert exit_.value.code == 2 and "no results table" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(spec), "--workers", "0"])
    assert "--workers 0: expected at least 1" in capsys.readouterr().err


def test_metric_names_cover_coflex_runs_metrics():
    import numpy as np

    from coflex.closed_loop import metrics
    from coflex.sweep import flat_metrics

    t = np.linspace(0.0, 3.0, 7)
    m = metrics(t, np.zeros((7, 3)), np.ones((7, 3)), np.zeros((7, 8)), np.ones((7, 6)), np.ones((7, 4)), 1.0)
    assert tuple(flat_metrics(m)) == METRICS


def test_a_worker_that_cannot_read_the_clients_fmus_builds_its_own_of_the_same_content(fmus, tmp_path,
                                                                                        monkeypatch):
    from coflex.fmus import build
    from coflex.sweep import tasks as sweep  # the module whose _warm_up and _PREPARED prepared_fmus uses

    kernels = build._kernel_cache_root()  # the machine's compiled kernels stay where they are
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(build, "_kernel_cache_root", lambda: kernels)
    monkeypatch.setattr(sweep, "_warm_up", lambda paths: None)  # no FMU loaded in this process
    monkeypatch.setattr(sweep, "_PREPARED", {})
    source = sweep.FmuSource.of(fmus)
    elsewhere = sweep.FmuSource({n: str(tmp_path / "not_here" / f"{n}.fmu") for n in fmus}, source.keys)
    paths = sweep.prepared_fmus(elsewhere)
    assert sweep.FmuSource.of(paths).keys == source.keys
    assert all(tmp_path in p.parents for p in paths.values())

    other = sweep.FmuSource(elsewhere.paths, {n: "0" * 16 for n in fmus})
    with pytest.raises(RuntimeError, match="install the same coflex version"):
        sweep.prepared_fmus(other)


def test_the_command_lines_take_every_default_from_the_fmus_parameter_tables():
    """One registry: Controller.fmu's table gives coflex run's, coflex hil's and a study's
    defaults; changed there (in a fresh process, before the rest is imported), it changes them all."""
    import subprocess
    import sys

    from coflex.cli import build_parser
    from coflex.fmus import controller_fmu
    from coflex.sweep import parameters

    run = build_parser().parse_args(["run"])
    hil = build_parser().parse_args(["hil", "--interface", "virtual"])
    for name, value in (("mu", run.mu), ("omega_c", run.omega_c), ("sample_period", run.step),
                        ("mu", hil.mu), ("omega_c", hil.omega_c), ("sample_period", 1.0 / hil.rate),
                        ("mu", parameters.PARAMETERS["mu"].default)):
        assert value == controller_fmu.default(name), name
    changed = subprocess.run([sys.executable, "-c", """
from coflex.fmus import controller_fmu as c
c.PARAMETERS["mu"] = (0.7, "changed")
from coflex.cli import build_parser
from coflex.run import RunSettings
from coflex.sweep.parameters import PARAMETERS
print(build_parser().parse_args(["run"]).mu, build_parser().parse_args(["hil", "--interface", "virtual"]).mu,
      RunSettings().mu, PARAMETERS["mu"].default)
"""], capture_output=True, text=True, check=True)
    assert changed.stdout.split() == ["0.7"] * 4
