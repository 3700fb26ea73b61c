"""``gipipe doctor``: what it says of a backend is what ``render`` finds, here and on a machine
without EGL (simulated honestly: glvnd's EGL loader pointed at a vendor file that does not
exist finds no driver, exactly as on a machine without one)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from gipipe.backends.registry import available_backends

ROOT = Path(__file__).resolve().parents[1]
STAGE = ROOT / "stages" / "cornell_box.usda"
# glvnd reads the EGL vendor (driver) list from this variable when it is set.
NO_EGL = {"__EGL_VENDOR_LIBRARY_FILENAMES": "/nonexistent/gipipe-no-egl-vendor.json"}


def _gipipe(*args, env=None, timeout=300):
    done = subprocess.run([sys.executable, "-m", "gipipe", *map(str, args)], capture_output=True,
                          text=True, env=dict(os.environ, **(env or {})), timeout=timeout)
    return done.returncode, done.stdout, done.stderr


def test_doctor_on_this_machine_finds_every_backend_usable(cli):
    code, out, err = cli("doctor", "--json")
    assert code == 0, out + err
    report = json.loads(out)
    assert [f["name"] for f in report["backends"]] == sorted(available_backends())
    assert all(f["ok"] for f in report["backends"]), report["backends"]
    required = [f for f in report["components"] if not f["optional"]]
    assert {f["name"] for f in required} >= {"OpenGL", "libLLVM", "Mitsuba"}
    assert all(f["ok"] for f in required), required
    # The human view says the same, one line per backend.
    code, out, _ = cli("doctor")
    lines = out.splitlines()
    assert code == 0 and lines[-1] == (f"{len(available_backends())} of "
                                       f"{len(available_backends())} backends can run here")
    for name in available_backends():
        assert sum(line.split(":")[0].split() == [name, "can", "run"] for line in lines) == 1


def test_without_egl_doctor_names_what_cannot_run_and_render_agrees(tmp_path):
    code, out, err = _gipipe("doctor", "--json", env=NO_EGL)
    report = json.loads(out)
    assert code == 1, err
    gl = next(f for f in report["components"] if f["name"] == "OpenGL")
    assert not gl["ok"] and "EGL" in gl["detail"]
    failing = [f for f in report["backends"] if not f["ok"]]
    usable = [f for f in report["backends"] if f["ok"]]
    assert failing and usable, report["backends"]
    assert all("EGL" in f["detail"] for f in failing), failing
    # What doctor said is what render finds: the first backend it refused fails to render
    # with the same reason, the first it passed renders, in the same environment.
    common = ["--resolution", "8x8", "--out", tmp_path / "out"]
    code, _, err = _gipipe("render", STAGE, "--backend", failing[0]["name"], *common, env=NO_EGL)
    assert code != 0 and "EGL" in err, err
    extra = ["--spp", "1", "--cache", "off"] if usable[0]["name"] == "reference" else []
    code, _, err = _gipipe("render", STAGE, "--backend", usable[0]["name"], *common, *extra,
                           env=NO_EGL)
    assert code == 0, err
    # A requested backend that cannot run: exit 1; one that can: exit 0.
    assert _gipipe("doctor", "--backends", failing[0]["name"], env=NO_EGL)[0] == 1
    code, out, _ = _gipipe("doctor", "--backends", usable[0]["name"], env=NO_EGL)
    assert code == 0 and out.splitlines()[-1] == "1 of 1 backends can run here"


def test_doctor_refuses_an_unknown_backend_in_one_line(cli):
    code, out, err = cli("doctor", "--backends", "nosuch")
    assert code == 2 and out == "" and len(err.strip().splitlines()) == 1
    assert "nosuch" in err and "registered:" in err


def test_backends_says_it_lists_registered_ones_and_points_at_doctor(cli):
    code, out, _ = cli("backends")
    assert code == 0 and "gipipe doctor" in out.splitlines()[-1]
