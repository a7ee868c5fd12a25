"""training.storage: a run directory kept in a storage (a path, a file:// URI, a filesystem with no local
files at all), copied incrementally, resumable at every moment; the sweep's plan and `qmlp report` read it."""

from __future__ import annotations

import json
import uuid
from pathlib import Path

import pytest

pytest.importorskip("pyarrow")

from training.storage import POINTER, RunSync, Storage, fetch_runs  # noqa: E402

NAME = "Pendulum-v1-td3-mlp-s0"
TINY = Path(__file__).resolve().parent.parent / "configs" / "tiny.yaml"


@pytest.fixture(params=["path", "file-uri", "memory"])
def storage(request, tmp_path) -> Storage:
    if request.param == "path":
        return Storage(str(tmp_path / "store"))
    if request.param == "file-uri":
        return Storage(f"file://{tmp_path}/store")
    import fsspec
    import pyarrow.fs as pafs

    memory = pafs.PyFileSystem(pafs.FSSpecHandler(fsspec.filesystem("memory")))
    return Storage(f"/store-{uuid.uuid4().hex}", filesystem=memory)


def write(path: Path, data: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(data)


def checkpoint(run: Path, step: int) -> None:
    """What a checkpoint at `step` leaves in a run directory: a state, a replay segment, the pointer; older states gone."""
    ck = run / "checkpoint"
    for old in ck.glob("state-*.pt"):
        old.unlink()
    write(ck / f"state-{step:012d}.pt", f"state {step}")
    write(ck / "buffer" / f"seg-{step - 200:012d}-{step:012d}.npz", f"segment {step}")
    write(ck / "latest.json", json.dumps({"state": f"state-{step:012d}.pt", "step": step}))


def local_files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def a_run(root: Path, step: int = 200) -> Path:
    run = root / NAME
    write(run / "config.json", '{"env": "Pendulum-v1"}')
    write(run / "progress.csv", "step\n0\n200\n")
    write(root / f"{NAME}.log", "step 200\n")
    checkpoint(run, step)
    return run


def test_push_copies_what_changed_and_pull_brings_the_run_back(storage, tmp_path):
    run = a_run(tmp_path / "a")
    sync = RunSync(storage, NAME, tmp_path / "a")
    assert sync.push() == 6  # config, progress, log, state, segment, pointer
    assert sync.push() == 0  # nothing changed
    with open(run / "progress.csv", "a") as f:
        f.write("400\n")
    assert sync.push() == 1
    assert storage.read_text(f"{NAME}/progress.csv") == "step\n0\n200\n400\n"
    back = RunSync(storage, NAME, tmp_path / "b")
    assert back.pull() == 200  # the step of the checkpoint it holds
    assert local_files(tmp_path / "b") == local_files(tmp_path / "a")
    assert back.push() == 0  # what was pulled counts as synced
    assert RunSync(storage, "another-run", tmp_path / "c").pull() is None  # nothing there: a new run


def test_the_pointer_goes_last_and_deletions_after_it(storage, tmp_path):
    run = a_run(tmp_path / "a")
    sync = RunSync(storage, NAME, tmp_path / "a")
    sync.push()
    calls = []
    upload, delete = storage.upload, storage.delete
    storage.upload = lambda local, rel: (calls.append(("upload", rel)), upload(local, rel))[1]  # type: ignore[method-assign]
    storage.delete = lambda rel: (calls.append(("delete", rel)), delete(rel))[1]  # type: ignore[method-assign]
    checkpoint(run, 400)
    sync.push()
    assert calls[-2:] == [("upload", f"{NAME}/{POINTER}"), ("delete", f"{NAME}/checkpoint/state-000000000200.pt")]
    assert {c[1] for c in calls[:-2]} == {f"{NAME}/checkpoint/state-000000000400.pt",
                                         f"{NAME}/checkpoint/buffer/seg-000000000200-000000000400.npz"}
    assert sorted(storage.files(f"{NAME}/checkpoint")) == sorted(
        f"{NAME}/checkpoint/{f}" for f in ("latest.json", "state-000000000400.pt",
                                           "buffer/seg-000000000000-000000000200.npz",
                                           "buffer/seg-000000000200-000000000400.npz"))


def test_a_push_cut_short_leaves_the_previous_checkpoint_whole(storage, tmp_path):
    run = a_run(tmp_path / "a")
    sync = RunSync(storage, NAME, tmp_path / "a")
    sync.push()
    checkpoint(run, 400)
    upload = storage.upload

    def dies_after_the_state(local, rel):  # the worker dies with the new state copied, its segment half-written
        if rel.endswith(".npz"):
            with storage.fs.open_output_stream(storage._path(rel) + ".part") as f:
                f.write(b"half a seg")
            raise OSError("worker killed")
        upload(local, rel)

    storage.upload = dies_after_the_state  # type: ignore[method-assign]
    with pytest.raises(OSError, match="worker killed"):
        sync.push()
    storage.upload = upload  # type: ignore[method-assign]
    # a new attempt finds the last whole checkpoint, never the half-written files
    again = RunSync(storage, NAME, tmp_path / "b")
    assert again.pull() == 200
    pulled = local_files(tmp_path / "b")
    assert json.loads(pulled[f"{NAME}/{POINTER}"])["state"] == "state-000000000200.pt"
    assert f"{NAME}/checkpoint/state-000000000200.pt" in pulled and not any(k.endswith(".part") for k in pulled)
    # its first push removes the leftovers (the .part and, once it has checkpointed again, the newer state)
    checkpoint(tmp_path / "b" / NAME, 400)
    again.push()
    assert not any(k.endswith(".part") for k in storage.files(NAME))
    assert storage.read_text(f"{NAME}/{POINTER}") == (tmp_path / "b" / NAME / POINTER).read_text()


def test_a_real_run_syncs_at_every_checkpoint_and_at_the_end(storage, tmp_path):
    from training.sweep import load_sweep_config, plan
    from training.trainer import train

    cfg = load_sweep_config(TINY)
    config = next(p.config for p in plan(cfg, tmp_path / "nowhere") if p.spec.name == NAME)
    sync = RunSync(storage, NAME, tmp_path / "scratch")
    synced = []

    def on_checkpoint(run_dir: Path, step: int) -> None:
        assert run_dir == sync.run_dir
        sync.push()
        synced.append((step, storage.read_text(f"{NAME}/{POINTER}")))

    train(config, sync.run_dir, log=lambda *a, **k: None, progress_bar=False, on_checkpoint=on_checkpoint)
    sync.push()
    assert [s for s, _ in synced] == [200, 400] and all(f'"step": {s}' in ptr for s, ptr in synced)
    RunSync(storage, NAME, tmp_path / "copy").pull()
    assert local_files(tmp_path / "copy") == local_files(tmp_path / "scratch")
    # the sweep's plan reads its status from the storage; qmlp report's copy holds what the tables need
    statuses = {p.spec.name: p.status for p in plan(cfg, store=storage)}
    assert statuses == {NAME: "done", "Pendulum-v1-td3-qmlp-s0": "new"}
    got = fetch_runs(storage, tmp_path / "report")
    assert sorted(local_files(got)) == [f"{NAME}/config.json", f"{NAME}/progress.csv"]


def test_local_paths_are_made_absolute_where_they_are_given(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    s = Storage("runs/sweep")
    assert s.uri == str(tmp_path / "runs" / "sweep") and s.url(NAME) == str(tmp_path / "runs" / "sweep" / NAME)
    assert Storage(f"file://{tmp_path}/x/").url(NAME) == f"file://{tmp_path}/x/{NAME}"
    with pytest.raises(ValueError, match="nosuchfs"):
        Storage("nosuchfs://bucket/prefix")
