"""The fault-injection and soak benches run (a couple of quick scenarios, a 5-job soak): the
harness drives the real service and measures at the J519 controller; the numbers are the
benches' (`cell bench faults`, `cell bench soak`), these tests only prove the harness works."""

import json

from cell.bench import faults
from cell.cli import main


def test_faults_bench_runs_quick_scenarios(tmp_path):
    out = tmp_path / "faults.json"
    rc = main(["bench", "faults", "--only", "bad_teach_inputs,j519_stop_in_first_cycles",
               "--json", str(out)])
    data = json.loads(out.read_text())
    by = {s["name"]: s for s in data["scenarios"]}
    assert set(by) == {"bad_teach_inputs", "j519_stop_in_first_cycles"}
    teach = by["bad_teach_inputs"]
    assert teach["extra"]["codes"] == {"approach_1e308": "direction_not_finite",
                                       "closing_parallel": "closing_axis_parallel",
                                       "reason_300_brackets": "accepted"}
    assert teach["unexpected"] == 0 and teach["records_lost"] == 0 and teach["ok"]
    stop = by["j519_stop_in_first_cycles"]
    runs = stop["extra"]["runs"]
    assert [r["k"] for r in runs] == [0, 1, 2, 3, 4]
    # the driver side of defect 4: never wedged in streaming, Stop on the wire once it streamed
    assert all(r["driver"] != "streaming" for r in runs)
    assert all(r["stop_packet"] for r in runs if r["after"] > 0)
    assert stop["unexpected"] == 0 and all(r["state"] == "stopped" for r in runs)
    assert rc == (0 if all(s["ok"] for s in data["scenarios"]) else 1)


def test_cell_recovers_from_a_silent_controller_on_reset(tmp_path):
    # The controller goes silent mid-execute: fault (controller_lost). Once it answers again,
    # the operator's reset must re-arm the driver (a silent J519 controller keeps no session):
    # without that every later job failed with controller_lost at its first joint read.
    out = tmp_path / "faults.json"
    main(["bench", "faults", "--only", "driver_late_statuses", "--json", str(out)])
    (late,) = json.loads(out.read_text())["scenarios"]
    assert late["error"] == "controller_lost" and late["unexpected"] == 0
    assert late["extra"]["next_job_after_reset"] == "succeeded", late["note"]
    assert late["ok"]


def test_faults_registry_covers_issue_12():
    names = set(faults.SCENARIOS)
    for state in ("idle_queued", "held", "stopped", "aborted", "fault", "execute"):
        assert {f"restart_{state}_sigterm", f"restart_{state}_kill9"} <= names
    assert {"abort_during_db_write_lock", "storage_locked_during_execute",
            "storage_full_during_execute", "storage_readonly_during_execute",
            "storage_deleted_during_execute", "j519_stop_in_first_cycles", "lock_order_stress",
            "states_before_rest", "interrupted_job_result", "bad_teach_inputs",
            "driver_packet_loss", "driver_late_statuses", "camera_failure_mid_job",
            "storage_stall_abort", "pendant_disconnect"} <= names


def test_soak_bench_runs_five_jobs(tmp_path):
    out = tmp_path / "soak.json"
    rc = main(["bench", "soak", "--jobs", "5", "--warmup", "2", "--interrupt", "1.0",
               "--seed", "3", "--json", str(out)])
    data = json.loads(out.read_text())
    assert sum(data["statuses"].values()) == 5  # final statuses of the 5 soak jobs
    assert sum(data["commands"].values()) == 5  # every job got a random command
    assert data["crashes"] == 0 and data["limit_violations"] == 0
    assert data["lost_rows"] == 0 and data["deadlocks"] == 0
    assert data["setpoints"] > 0 and data["memory_growth_mb"] is not None
    assert rc == (0 if data["pass"] else 1)
