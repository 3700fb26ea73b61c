"""The job model (`gipipe.jobs`): one key function over inputs and code versions, records that
match only their key, locks, job paths; and the layering the pipeline keeps (it reaches
backends only through the registry, I/O knows files)."""
from __future__ import annotations

import ast
import fcntl
from pathlib import Path

import numpy as np
import pytest

import gipipe  # noqa: F401
from gipipe import jobs
from gipipe.backends.mitsuba import bake, cache
from gipipe.backends.registry import available_backends, get_backend
from gipipe.jobs import JobId, job_key, job_lock, read_record, write_record

ROOT = Path(__file__).resolve().parents[1]


def _declared_versions() -> dict:
    """{backend: the backend} of every registered backend that declares a code version."""
    found = {name: get_backend(name) for name in available_backends()
             if get_backend(name).code_version is not None}
    assert found, "no backend declares a code_version: job keys would ignore backend code"
    return found


def test_the_key_covers_every_code_version(monkeypatch):
    base = job_key(kind="score", digest="abc")
    assert base == job_key(digest="abc", kind="score")    # order-free, deterministic
    assert base != job_key(kind="score", digest="abd")
    with monkeypatch.context() as patch:
        patch.setattr(gipipe.jobs, "__version__", gipipe.__version__ + "x")
        assert job_key(kind="score", digest="abc") != base, "gipipe version"
    for name, backend in _declared_versions().items():
        with monkeypatch.context() as patch:
            patch.setattr(backend, "code_version", backend.code_version + 1)
            assert job_key(kind="score", digest="abc") != base, name


def test_the_declared_versions_are_the_modules_constants():
    """The reference's and the bake's code versions are the numbers their modules keep (and
    a key made before backends declared them is the key made now)."""
    declared = {name: backend.code_version for name, backend in _declared_versions().items()}
    assert declared["reference"] == cache.REFERENCE_VERSION
    assert declared["bake"] == bake.BAKE_VERSION
    assert jobs.code_versions() == {"gipipe": gipipe.__version__, **declared}


def test_the_key_hashes_array_content():
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    assert job_key(x=a) == job_key(x=a.copy())
    assert job_key(x=a) != job_key(x=a.reshape(3, 2))             # shape is content
    assert job_key(x=a) != job_key(x=a.astype(np.float64))        # so is the dtype
    b = a.copy()
    b[1, 2] = np.nextafter(b[1, 2], np.float32(10))
    assert job_key(x=a) != job_key(x=b)


def test_reference_cache_and_bake_keys_move_with_the_code_versions(monkeypatch):
    class Plan:
        aovs = ("ao",)

    class Scene:
        def digest(self):
            return "scene"

    class Settings:
        def to_dict(self):
            return {"spp": 4, "cache_dir": "/somewhere"}

    reference = cache.cache_key(Scene(), Settings(), Plan())
    channel = bake._hash("ao", 1.5, np.ones(3))
    for name, backend in _declared_versions().items():
        with monkeypatch.context() as patch:
            patch.setattr(backend, "code_version", backend.code_version + 1)
            assert cache.cache_key(Scene(), Settings(), Plan()) != reference, name
            assert bake._hash("ao", 1.5, np.ones(3)) != channel, name


def test_a_record_is_reused_only_under_its_key(tmp_path):
    job = JobId("stage", "ssao", "default")
    record = write_record(tmp_path, job, "k1", [{"metric": "mse", "value": 0.5}], time_ms=3.0)
    assert record["stage"] == "stage" and record["backend"] == "ssao" and record["time_ms"] == 3.0
    assert read_record(tmp_path, job, "k1") == record
    assert read_record(tmp_path, job, "k2") is None
    assert read_record(tmp_path, JobId("stage", "ssao", "high"), "k1") is None
    job.paths(tmp_path)[0].write_text("{ torn")
    assert read_record(tmp_path, job, "k1") is None


def test_a_held_job_is_skipped_without_waiting(tmp_path):
    job = JobId("stage", "gtao", "default")
    with job_lock(tmp_path, job) as held:
        assert held
        with open(job.paths(tmp_path)[1], "a+") as other:   # another process's view
            with pytest.raises(BlockingIOError):
                fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
    with job_lock(tmp_path, job, blocking=False) as held:
        assert held


def test_job_identity_is_a_tuple_of_fields():
    job = JobId("stage", "bake", "high")
    assert job == ("stage", "bake", "high", None, None) and job.label == "bake/high"
    assert job.fields() == {"stage": "stage", "backend": "bake", "preset": "high"}
    record, lock = job.paths("/out")
    assert record == Path("/out/_jobs/stage/bake/high.json")
    assert lock == Path("/out/_jobs/stage/bake/.high.lock")
    assert jobs.job_paths("/out", *job) == (record, lock)
    # A shot's frame is one more field: one more folder, one more label part.
    frame = JobId("stage", "bake", "high", "f0003")
    assert frame.label == "bake/high/f0003" and frame.fields()["frame"] == "f0003"
    assert frame.paths("/out") == (Path("/out/_jobs/stage/bake/high/f0003.json"),
                                   Path("/out/_jobs/stage/bake/high/.f0003.lock"))
    # A reference at a spp of its own carries it as a field; its preset label already names
    # the job, so the path and label are those of the label alone.
    lower = JobId("stage", "reference", "spp16", spp=16)
    assert lower.spp == 16 and lower.fields()["spp"] == 16 and lower.label == "reference/spp16"
    assert lower.paths("/out")[0] == Path("/out/_jobs/stage/reference/spp16.json")


def test_failures_are_one_line_naming_the_stage_and_the_job():
    job = JobId("s", "ssao", "default")
    line = jobs.job_failure("/x/s.usda", job, RuntimeError("bad\n  thing"))
    assert line.message == "/x/s.usda: ssao/default: RuntimeError: bad thing"
    stage = jobs.stage_failure("/x/s.usda", gipipe.errors.StageError("/x/s.usda", "no camera"))
    assert stage.message.startswith("/x/s.usda") and stage.input_error


def _imports(relative: str) -> set[str]:
    tree = ast.parse((ROOT / relative).read_text())
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return found


@pytest.mark.parametrize("module, forbidden", [
    ("gipipe/scoring/score.py", "gipipe.backends.gl"),  # geometry AOVs come through the registry
    ("gipipe/distributed.py", "gipipe.backends.gl.gbuffer"),
    ("gipipe/io/outputs.py", "gipipe.backends"),        # I/O knows files, not backends
    ("gipipe/scoring/report.py", "gipipe.scoring.score"),
    ("gipipe/render.py", "gipipe.backends.gl"),
    ("gipipe/jobs.py", "gipipe.backends.mitsuba"),      # backends declare their code versions
])
def test_layers_reach_backends_only_through_the_registry(module, forbidden):
    bad = sorted(m for m in _imports(module) if m == forbidden or m.startswith(forbidden + "."))
    assert not bad, f"{module} imports {bad}"
    text = (ROOT / module).read_text()
    assert "._context" not in text and "__dataclass_fields__" not in text
