"""Process replay: registered cores fed a recorded log in lockstep reproduce their reference outputs; a change
of behaviour is caught and named; references regenerate; the log is the one its generator writes."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import pytest

from conftest import REPO
from study import process_replay as PR
from bus.core import Core, Out

DATA = REPO / "tests" / "data" / "process_replay"


@pytest.mark.parametrize("name", sorted(PR.PROCESSES))
def test_registered_processes_match_their_references(name):
    diffs = PR.check(PR.PROCESSES[name])
    assert not diffs, "\n".join(diffs)


def test_the_replay_exercises_staleness_rejects_and_wakeups():
    plant = PR.run_process(PR.PROCESSES["toyplant"])
    # 20 Hz ticks over the 6 s log; the 0.6 s dropout makes the command stale, so the plant stops.
    assert 115 <= len(plant) <= 121
    thr = [(o["t_ns"] / 1e9, o["fields"]["applied_throttle"]) for o in plant]
    assert any(2.2 < t < 2.6 and v == 0.0 for t, v in thr) and any(t > 3 and v > 0.5 for t, v in thr)
    assert all(o["key"] == "whill.state" for o in plant)
    tracker = PR.run_process(PR.PROCESSES["toytracker"])
    assert len(tracker) == 60  # woken by every fix
    assert sum(not o["valid"] for o in tracker) >= 4  # the invalid heading burst
    assert all(o["fields"]["rp1"] != [0.0, 0.0] for o in tracker if o["valid"])


def test_a_behaviour_change_is_caught_and_named(tmp_path):
    base = PR.PROCESSES["toyplant"]
    good = PR.load_core(base.core)

    class Drifted(type(good)):
        def step(self, inp, now_ns):
            outs = super().step(inp, now_ns)
            for o in outs:
                o.fields["applied_throttle"] = min(1.0, o.fields["applied_throttle"] * 1.001)
            return outs

    diffs = PR.check(dataclasses.replace(base, core=Drifted))
    assert diffs and "fields.applied_throttle" in diffs[0] and "!= reference" in diffs[0]
    # Within a looser tolerance the same drift passes; timing fields are never compared.
    assert PR.check(dataclasses.replace(base, core=Drifted, rtol=1e-2)) == []

    class Extra(type(good)):
        def step(self, inp, now_ns):
            return super().step(inp, now_ns) * 2

    diffs = PR.check(dataclasses.replace(base, core=Extra))
    assert diffs[0].startswith("toyplant: 240 outputs, the reference has 120")


def test_update_writes_a_reference_that_then_matches(tmp_path):
    class Echo(Core):
        name = "echo"
        inputs = {"cmd": "control.cmd"}
        outputs = ("control.actuator",)
        rate_hz = 0.0
        wake_on = ("cmd",)

        def step(self, inp, now_ns):
            c = inp.fresh("cmd")
            return [Out("control.actuator", {"engaged": c is not None, "reason": "", "filter_active": False,
                                              "steering": c["steering"] if c else 0.0,
                                              "throttle": c["throttle"] if c else 0.0, "plan_age_ms": 1.0},
                        valid=c is not None)]

    cfg = PR.ProcessConfig("echo", core=Echo, log=str(DATA / "drive.mcap"), ref=str(tmp_path / "echo.ref.json"))
    assert PR.check(cfg)[0].startswith("echo: no reference")
    PR.update(cfg)
    ref = json.loads((tmp_path / "echo.ref.json").read_text())
    assert ref["process"] == "echo" and len(ref["outputs"]) == 108  # 108 good commands woke it, not the bad one
    assert PR.check(cfg) == []
    # A different log than the reference was made from is named.
    other = tmp_path / "other.mcap"
    other.write_bytes((DATA / "drive.mcap").read_bytes())
    ref["log_sha256"] = "0" * 64
    (tmp_path / "echo.ref.json").write_text(json.dumps(ref))
    assert "changed since the reference was made" in PR.check(cfg)[0]


def test_the_checked_in_log_is_what_its_generator_writes(tmp_path):
    before = (DATA / "drive.mcap").read_bytes()
    r = subprocess.run([sys.executable, str(DATA / "make_logs.py"), str(tmp_path)], capture_output=True, text=True,
                       cwd=REPO)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "drive.mcap").read_bytes() == before


def test_command_line(capsys):
    assert PR.main(["--list"]) == 0
    assert "toyplant" in capsys.readouterr().out
    assert PR.main(["toyplant"]) == 0
    assert "toyplant: ok" in capsys.readouterr().out
    assert PR.main(["nope"]) == 2
