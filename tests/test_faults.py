"""Faults an adversarial user meets: damaged caches, a workdir made by another config, two jobs on
one workdir, nonsense configs, NaN losses, damaged checkpoints, full disks, dead parents, and
checkpoint files that try to run code. Each gets a clear message or a repair, never garbage."""
import contextlib
import errno
import io
import json
import os
import pickle
import signal
import struct
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import ml_collections as mlc
import numpy as np
import pytest

from largead_jax.defaults import base_config, synthetic_source
from largead_jax.prepared import cache
from largead_jax.prepared.prepare import prepare

ROOT = Path(__file__).parents[1]


def _data_config(seed=0, scenes=1, frames=2):
    c = base_config()
    c.data.sources = mlc.ConfigDict(dict(k=synthetic_source("kitti_like", scenes, 1, frames, seed=seed)))
    c.data.superpixel_kinds = ("slic",)
    c.data.prepare_workers = 1
    c.pretrain.superpixel_kind = "slic"
    c.loss.cdp.enabled = False
    return c


def test_a_damaged_cache_file_is_repaired_by_running_prepare_again(tmp_path):
    c = _data_config()
    root = prepare(c, tmp_path, progress=False, splits=("train",))
    d = cache.source_dir(root, "synthetic:kitti_like", "train")
    frame_file = d / "frames" / "train-0000_000001.npz"
    good = frame_file.read_bytes()
    frame_file.write_bytes(good[: len(good) // 3])
    src = cache.PreparedSource(root, "train", "synthetic:kitti_like")
    with pytest.raises(cache.CacheError, match="train-0000_000001.npz.*re-run prepare"):
        src[1]
    prepare(c, tmp_path, progress=False, splits=("train",))  # what the error says to do
    assert frame_file.read_bytes() == good
    frame_file.unlink()  # a deleted file, too
    prepare(c, tmp_path, progress=False, splits=("train",))
    assert frame_file.read_bytes() == good
    rec = d / "done" / "train-0000_000000.json"
    rec.write_text(rec.read_text()[:40])  # a truncated done record is redone, not a JSONDecodeError
    prepare(c, tmp_path, progress=False, splits=("train",))
    assert json.loads(rec.read_text())["frame"] == "frames/train-0000_000000.npz"
    tmp_rec = d / "temporal" / "train-0000_000000.json"
    tmp_rec.write_text("{")  # so is a damaged temporal record
    prepare(c, tmp_path, progress=False, splits=("train",))
    assert json.loads(tmp_rec.read_text())["partner"] == "train-0000_000001"


def test_prepared_data_follow_the_config(tmp_path):
    from largead_jax.data import load_source

    prepare(_data_config(seed=0, scenes=2), tmp_path, progress=False, splits=("train",))
    root = prepare(_data_config(seed=5, scenes=1), tmp_path, progress=False, splits=("train",))
    src = cache.PreparedSource(root, "train", "synthetic:kitti_like")
    assert src.items == ["train-0000_000000", "train-0000_000001"]  # the second scene's items were dropped
    want = load_source("synthetic:kitti_like", split="train", num_scenes=1, frames_per_scene=2, seed=5)
    for i in range(2):  # the seed-5 scans, not the seed-0 ones kept under the same names
        np.testing.assert_array_equal(src[i].points, want[i].points)
    ids, j, pids = src.temporal(0)  # and segments recomputed from the new frames
    assert len(ids) == len(want[0].points) and len(pids) == len(want[1].points)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, request):
    """A 2-step pretraining run (checkpoints at 1 and 2) on the tiny prepared data."""
    from largead_jax.train.loop import pretrain

    c, root = request.getfixturevalue("tiny_prepared")
    c = c.copy_and_resolve_references()
    c.pretrain.update(steps=2, checkpoint_every=1, keep_checkpoints=3)
    work = tmp_path_factory.mktemp("trained")
    state, _ = pretrain(c, work, progress=False)
    return c, work, state


def _copy(src, dst):
    import shutil

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".lock*"))
    return dst


def test_checkpoints_of_another_config_are_refused_then_moved_aside_on_request(trained, tmp_path):
    from largead_jax.train.checkpoint import CheckpointError
    from largead_jax.train.loop import pretrain

    c, work, _ = trained
    work = _copy(work, tmp_path / "w")
    for key, value, shown in (("pretrain.lr", 2e-3, "pretrain.lr: 0.001 -> 0.002"), ("seed", 1, "seed: 0 -> 1")):
        c2 = c.copy_and_resolve_references()
        *path, field = key.split(".")
        (c2[path[0]] if path else c2)[field] = value
        with pytest.raises(CheckpointError) as e:
            pretrain(c2, work, progress=False)
        assert shown in str(e.value) and "--config.restart=True" in str(e.value) and str(work) in str(e.value)
    c2 = c.copy_and_resolve_references()
    c2.seed, c2.restart = 1, True  # another seed: the same compiled step as the fixture's run
    state, last = pretrain(c2, work, progress=False)
    assert int(state.step) == 2 and last["step"] == 2
    stale = sorted(p.name for p in work.iterdir() if ".stale-" in p.name)
    assert [s.split(".stale-")[0] for s in stale] == ["checkpoints", "metrics.jsonl"]  # nothing lost
    _, last = pretrain(c, _copy(trained[1], tmp_path / "again"), progress=False)  # the same config: nothing to do
    assert last["step"] == 2 and np.isfinite(last["loss"])


def test_a_damaged_latest_checkpoint_falls_back_to_the_newest_intact_one(trained, tmp_path, caplog):
    from largead_jax.train.loop import pretrain

    c, work, state = trained
    work = _copy(work, tmp_path / "w")
    (work / "checkpoints" / "2" / "state" / "manifest.ocdbt").unlink()
    with caplog.at_level("WARNING"):
        again, last = pretrain(c, work, progress=False)
    assert any("checkpoints/2 is damaged" in r.getMessage() for r in caplog.records)
    assert (work / "checkpoints.damaged" / "2").is_dir()
    assert last["step"] == 2  # step 2 was redone from the intact step 1 ...
    for x, y in zip(jax_leaves(state), jax_leaves(again)):  # ... and ends where the uninterrupted run did
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("fault", [OSError(errno.EIO, "Input/output error"), MemoryError(),
                                   ValueError("UNAVAILABLE: the network filesystem did not answer")])
def test_a_transient_read_error_moves_nothing(trained, tmp_path, monkeypatch, fault):
    """A flaky filesystem or a lack of memory is not damage: the run stops with one message and
    every checkpoint, the metrics and any earlier damaged copy stay where they are."""
    from largead_jax.train.checkpoint import CheckpointError, Checkpointer
    from largead_jax.train.loop import pretrain

    c, work, _ = trained
    work = _copy(work, tmp_path / "w")
    tree = lambda: sorted(str(p.relative_to(work)) for p in work.rglob("*") if not p.name.startswith(".lock"))  # noqa: E731
    before = tree()
    metrics = (work / "metrics.jsonl").read_bytes()

    def flaky(self, like, step):
        raise fault

    monkeypatch.setattr(Checkpointer, "_restore_step", flaky)
    with pytest.raises(CheckpointError, match=r"checkpoints/2: could not be read .*nothing was moved"):
        pretrain(c, work, progress=False)
    assert tree() == before
    assert (work / "metrics.jsonl").read_bytes() == metrics


def test_damage_is_kept_and_readers_of_another_workdir_move_nothing(trained, tmp_path):
    """Export and a downstream job's backbone pass over a damaged step of another job's folder
    without touching it; its owner sets it aside, next to (never over) an earlier damaged copy;
    a run whose checkpoints are all damaged keeps its metrics when it starts over."""
    from largead_jax.train.checkpoint import CheckpointError, Checkpointer, load_backbone

    _, work, state = trained
    work = _copy(work, tmp_path / "w")
    ck = work / "checkpoints"
    (ck / "2" / "state" / "manifest.ocdbt").unlink()
    before = sorted(str(p.relative_to(work)) for p in work.rglob("*"))
    params, _, meta = load_backbone(ck)
    assert meta["step"] == 1 and sorted(str(p.relative_to(work)) for p in work.rglob("*")) == before
    (work / "checkpoints.damaged" / "2").mkdir(parents=True)
    (work / "checkpoints.damaged" / "2" / "earlier").write_text("an earlier damaged copy")
    with Checkpointer(ck, 1, 3) as owner:
        owner.restore(state)
    assert (work / "checkpoints.damaged" / "2" / "earlier").exists() and (work / "checkpoints.damaged" / "2.1").is_dir()
    (ck / "1" / "meta" / "metadata").write_text("{")
    with pytest.raises(CheckpointError, match="no intact checkpoint left"):
        with Checkpointer(ck, 1, 3) as owner:
            owner.restore(state)
    metrics = (work / "metrics.jsonl").read_text()
    assert metrics
    with Checkpointer(ck, 1, 3) as owner:  # the next run's resume: nothing intact, it starts over
        assert owner.resume(state, work / "metrics.jsonl")[1:] == (None, 0)
    kept = list(work.glob("metrics.jsonl.before-damage-*"))
    assert len(kept) == 1 and kept[0].read_text() == metrics
    assert sorted(p.name for p in (work / "checkpoints.damaged").iterdir()) == ["1", "2", "2.1"]


def test_a_full_disk_while_checkpointing_is_one_error_line_and_resumes(trained, tmp_path, monkeypatch, capsys):
    import orbax.checkpoint as ocp

    from largead_jax.main import reported_errors
    from largead_jax.train.loop import pretrain

    import shutil

    c3, work, _ = trained
    work = _copy(work, tmp_path / "w")
    shutil.rmtree(work / "checkpoints" / "2")  # step 2 is to be written again

    def full(self, step, *a, **k):  # what tensorstore raises when the disk fills mid-write
        raise ValueError(f"RESOURCE_EXHAUSTED: Error writing local file \"{work}/checkpoints/2.orbax-checkpoint-tmp/"
                         "state/d/0\": No space left on device [OS error code: 28]\n" + "tensorstore_spec ...\n" * 500)

    monkeypatch.setattr(ocp.CheckpointManager, "save", full)
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        with reported_errors():
            pretrain(c3, work, progress=False)
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert e.value.code == 1 and len(err) == 1, err[:5]
    assert err[0].startswith("error: OSError: [Errno 28] writing checkpoint ") and "checkpoints/2: no space left" in err[0]
    monkeypatch.undo()
    _, last = pretrain(c3, work, progress=False)  # space freed: it resumes from step 1
    assert last["step"] == 2 and (work / "checkpoints" / "2").is_dir()


def jax_leaves(tree):
    import jax

    return [np.asarray(v) for v in jax.tree_util.tree_leaves(tree)]


def test_a_nan_loss_stops_training_and_saves_nothing(tiny_prepared, tmp_path):
    from largead_jax.common.errors import NonFiniteLoss
    from largead_jax.train.loop import pretrain

    c, _ = tiny_prepared
    c = c.copy_and_resolve_references()
    c.pretrain.update(steps=2, checkpoint_every=1)
    c.loss.vfm.weight = float("nan")  # what validation refuses; the loop must stop it too
    with pytest.raises(NonFiniteLoss, match="step 1: loss nan"):
        pretrain(c, tmp_path, progress=False)
    assert not any((tmp_path / "checkpoints").glob("[0-9]*"))
    assert (tmp_path / "metrics.jsonl").read_text() == ""


def test_nonsense_configs_are_refused_before_any_work(tmp_path):
    from largead_jax.config_check import ConfigError
    from largead_jax.main import run

    c = _data_config()
    c.pretrain.update(steps=-1, lr=float("nan"), checkpoint_every=0, batch_size=3)
    c.model.arch = "nope"
    c.finetune.batch_size = 0
    with pytest.raises(ConfigError) as e:
        run(c, tmp_path / "w")
    msg = str(e.value)
    for part in ("pretrain.steps: -1", "pretrain.lr: nan", "pretrain.checkpoint_every: 0", "finetune.batch_size: 0",
                 "model.arch: 'nope'", "batch_size / num_shards = 3"):
        assert part in msg, part
    assert not (tmp_path / "w").exists()


def test_a_probe_that_cannot_fit_fails_before_pretraining(tiny_prepared, tmp_path):
    from largead_jax.main import run
    from largead_jax.sparse.kernel_map import CapacityError

    c, _ = tiny_prepared
    c = c.copy_and_resolve_references()
    c.model.probe_buckets = (2048,)
    with pytest.raises(CapacityError, match=r"linear probe on nusc \(train\).*probe\.max_points_per_scan"):
        run(c, tmp_path)
    assert not (tmp_path / "checkpoints").exists()
    c.probe.update(max_points_per_scan=1500, crop="spatial")  # the way out the message names
    from largead_jax.config_check import check_capacities

    check_capacities(c, c.data.dataset_dir)


def _holder(workdir, how="hold({!r})"):
    code = ("import sys, time; from largead_jax.common.lock import hold, hold_data\n"
            f"with {how.format(str(workdir))}:\n    print('held', flush=True); time.sleep(600)")
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_a_second_job_on_a_workdir_stops_at_once_and_a_dead_holder_leaves_no_lock(tmp_path):
    from largead_jax.common.lock import WorkdirBusy, hold
    from largead_jax.main import run

    p = _holder(tmp_path)
    try:
        t = time.perf_counter()
        with pytest.raises(WorkdirBusy, match=f"in use by another job \\(pid {p.pid} "):
            run(_data_config(), tmp_path)
        assert time.perf_counter() - t < 5
    finally:
        _kill(p)
    with hold(tmp_path):  # the kernel released the dead process's lock
        with hold(tmp_path):  # and it is re-entrant within a process
            pass
    assert not list(tmp_path.glob(".lock*.owner"))  # the dead holder's note went with its lock


def _kill(p):
    p.send_signal(signal.SIGKILL)
    p.wait()
    p.stdout.close()


@contextlib.contextmanager
def _held(folder, how):
    """Another process holding `folder` as `how` says, for the block."""
    p = _holder(folder, how)
    try:
        yield p
    finally:
        _kill(p)


def test_one_lock_protocol_for_workdirs_and_prepared_data(tmp_path):
    """A plain job is refused where one process of a multi-process job works (and the reverse);
    a job reading prepared data keeps a second workdir's prepare from rewriting them, while
    another reader and a different shard of a sharded prepare go on."""
    from largead_jax.common.lock import WorkdirBusy, hold, hold_data
    from largead_jax.main import run

    data = tmp_path / "shared_data"
    with _held(tmp_path / "w", "hold({!r}, tag='.process0')") as p:
        with pytest.raises(WorkdirBusy, match=f"w: in use by another job \\(pid {p.pid} "):
            run(_data_config(), tmp_path / "w")
        with hold(tmp_path / "w", tag=".process1"):  # its partner process is welcome
            pass
        with pytest.raises(WorkdirBusy), hold(tmp_path / "w", tag=".process0"):
            pass
    c = _with_dir(_data_config(), str(data))
    prepare(c, tmp_path / "a", progress=False, splits=("train",))
    with _held(data, "hold_data({!r})"):   # a job of workdir a reading them
        with pytest.raises(WorkdirBusy, match="shared_data: in use by another job .*point data.dataset_dir elsewhere"):
            prepare(_with_dir(_data_config(seed=3), str(data)), tmp_path / "b", progress=False, splits=("train",))
        with hold_data(data):  # a second reader
            pass
        # a second job of the same config finds the data prepared: it reads them beside the first
        assert prepare(c, tmp_path / "b", progress=False, splits=("train",)) == data
    with _held(data, "hold_data({!r}, writing=True)"):  # a full prepare at work
        with pytest.raises(WorkdirBusy, match="shared_data: in use by another job"):
            run(_with_dir(_data_config(), str(data)), tmp_path / "b")
    with _held(data, "hold_data({!r}, tag='.shard0of2')"):
        with hold_data(data, tag=".shard1of2"):  # the other shard writes side by side
            pass
        with pytest.raises(WorkdirBusy), hold_data(data, tag=".shard0of2"):
            pass


def _with_dir(c, d):
    c.data.dataset_dir = d
    return c


def _children(pid):
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
            except (OSError, IndexError, ValueError):
                pass
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="worker death signal is Linux's prctl")
def test_prepare_workers_exit_when_their_parent_is_killed(tmp_path):
    code = ("import ml_collections as mlc\nfrom largead_jax.defaults import base_config, synthetic_source\n"
            "from largead_jax.prepared.prepare import prepare\nc = base_config()\n"
            "c.data.sources = mlc.ConfigDict(dict(k=synthetic_source('nuscenes_like', 6, 1, 8)))\n"
            "c.data.superpixel_kinds = ('slic',)\nc.data.prepare_workers = 2\n"
            f"prepare(c, {str(tmp_path)!r}, progress=False)\n")
    p = subprocess.Popen([sys.executable, "-c", code])
    try:
        for _ in range(300):
            kids = _children(p.pid)
            if len(kids) >= 2:
                break
            time.sleep(0.1)
        assert len(kids) >= 2, "no workers started"
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    for _ in range(100):
        alive = [k for k in kids if Path(f"/proc/{k}").exists() and "Z" not in _state(k)]
        if not alive:
            break
        time.sleep(0.1)
    assert not alive


def _state(pid):
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"


def test_a_full_disk_names_the_file_and_the_job_ends_in_a_few_lines(tmp_path, monkeypatch):
    from largead_jax.common import files

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(files.os, "fsync", full)
    with pytest.raises(OSError, match=r"writing .*frames/train-0000_000000\.npz: No space left") as e:
        prepare(_data_config(), tmp_path, progress=False)
    assert e.value.errno == errno.ENOSPC and e.value.filename.endswith("train-0000_000000.npz")
    assert not list(tmp_path.rglob("*.tmp"))  # no partial file left behind
    monkeypatch.undo()
    r = subprocess.run([sys.executable, "-m", "largead_jax.main", f"--config={ROOT / 'configs' / 'multisource.py'}:smoke",
                        f"--workdir={tmp_path / 'w'}", "--config.pretrain.steps=-1", "--config.pretrain.lr=nan"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and "xla_bridge" not in ln and "libtpu" not in ln]
    assert len(lines) <= 4 and lines[0].startswith("error: ConfigError: invalid config"), r.stderr[-2000:]
    assert "pretrain.steps: -1" in r.stderr and "pretrain.lr: nan" in r.stderr


@pytest.mark.parametrize("variant, args, what", [
    ("smoke", ["--shard=0/0"], "error: --shard '0/0': expected i/n with n >= 1 and 0 <= i < n"),
    ("smoke", ["--shard=1/2"], "splits the preparation only"),
    ("smoke", ["--config.pretrain.stepz=5"],
     "--config.pretrain.stepz: no such config key ('stepz' Did you mean \"steps\""),
    ("smoke", ["--config.pretrain.steps=abc"], "--config.pretrain.steps=abc: invalid literal for int()"),
    ("smok", [], "unknown config variant 'smok': this config takes ['smoke']"),
    ("smoke", [f"--config.seed={2**64}"], "invalid config: seed: 18446744073709551616 must be an integer in [0, 4294967295]")])
def test_a_bad_flag_is_one_error_line_before_any_work(tmp_path, variant, args, what):
    config = f"--config={ROOT / 'configs' / 'multisource.py'}:{variant}"
    r = subprocess.run([sys.executable, "-m", "largead_jax.main", config, f"--workdir={tmp_path / 'w'}", *args],
                       capture_output=True, text=True, timeout=300)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and "xla_bridge" not in ln and "libtpu" not in ln]
    assert r.returncode != 0 and lines == [lines[0]] and lines[0].startswith("error:") and what in lines[0], \
        r.stderr[-2000:]
    assert not (tmp_path / "w").exists()  # nothing prepared


# ---------------------------------------------------------------------- checkpoints running code
class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _legacy(parts: dict) -> bytes:
    """A legacy torch.save file: magic, protocol, system info, the state dict, the storage keys,
    then each storage (u64 count + raw). `parts` replaces any of the pickles."""
    buf = io.BytesIO()
    for name, value in (("magic", 0x1950A86A20F9469CFC6C), ("protocol", 1001), ("sys_info", {"little_endian": True}),
                        ("state", {}), ("keys", [])):
        pickle.dump(parts.get(name, value), buf, protocol=2)
    return buf.getvalue()


@pytest.mark.parametrize("prefer_torch", [False, True])
@pytest.mark.parametrize("position", ["magic", "protocol", "sys_info", "state", "keys", "zip"])
def test_loading_a_checkpoint_runs_no_code(tmp_path, position, prefer_torch):
    from largead_jax.models.torch_checkpoint import TorchCheckpointError, load_state_dict

    marker = tmp_path / "ran"
    path = tmp_path / "weights.pth"
    if position == "zip":
        with zipfile.ZipFile(path, "w") as z:
            z.writestr("archive/data.pkl", pickle.dumps({"w": _Evil(marker)}, protocol=2))
            z.writestr("archive/version", "3\n")
    else:
        path.write_bytes(_legacy({position: _Evil(marker)}) + struct.pack("<q", 0))
    if prefer_torch:
        pytest.importorskip("torch")
    with pytest.raises(TorchCheckpointError, match="weights.pth"):
        load_state_dict(path, prefer_torch=prefer_torch)
    assert not marker.exists()


def test_a_tensor_view_outside_its_storage_is_refused(tmp_path):
    """A legacy file whose storage holds fewer elements than its tensor claims (as_strided would
    read the memory past it)."""
    torch = pytest.importorskip("torch")
    from largead_jax.models.torch_checkpoint import TorchCheckpointError, load_state_dict

    path = tmp_path / "short.pth"
    torch.save({"w": torch.arange(4, dtype=torch.float32)}, path, _use_new_zipfile_serialization=False)
    data = path.read_bytes()
    tail = struct.pack("<q", 4) + np.arange(4, dtype=np.float32).tobytes()
    assert data.endswith(tail)
    path.write_bytes(data[: -len(tail)] + struct.pack("<q", 2) + np.arange(2, dtype=np.float32).tobytes())
    with pytest.raises(TorchCheckpointError, match="short.pth.*outside its storage"):
        load_state_dict(path, prefer_torch=False)



def _zip_checkpoint(path, pkl: bytes, entries=(), compress=zipfile.ZIP_STORED):
    with zipfile.ZipFile(path, "w", compression=compress) as z:
        z.writestr("archive/data.pkl", pkl)
        z.writestr("archive/version", "3\n")
        for name, data in entries:
            z.writestr(f"archive/data/{name}", data)
    return path


def _tensor_pkl(numel: int, size: tuple, stride: tuple) -> bytes:
    """data.pkl of {"w": a float tensor over storage "0"}, written opcode by opcode as torch.save
    writes it (protocol 2), with whatever sizes the test claims."""
    def num(n):  # LONG1: any size of integer
        b = int(n).to_bytes((int(n).bit_length() + 8) // 8, "little", signed=True)
        return b"\x8a" + bytes([len(b)]) + b

    def text(t):
        return b"X" + struct.pack("<I", len(t)) + t.encode()

    def tup(vals):
        return b"(" + b"".join(num(v) for v in vals) + b"t"

    storage = b"(" + text("storage") + b"ctorch\nFloatStorage\n" + text("0") + text("cpu") + num(numel) + b"tQ"
    tensor = (b"ctorch._utils\n_rebuild_tensor_v2\n(" + storage + num(0) + tup(size) + tup(stride)
              + b"\x89ccollections\nOrderedDict\n)RtR")
    return b"\x80\x02}" + text("w") + tensor + b"s."


@pytest.mark.parametrize("prefer_torch", [False, True])
def test_a_pth_that_claims_more_than_it_holds_is_refused_before_allocating(tmp_path, prefer_torch):
    """A stride-0 view of 2**31 elements over one float, a storage claiming 2**34 elements, a
    deflated bomb, 50,000 nested lists: TorchCheckpointError naming the file, nothing allocated."""
    from largead_jax.models.torch_checkpoint import TorchCheckpointError, load_state_dict

    if prefer_torch:
        pytest.importorskip("torch")
    one = np.ones(1, np.float32).tobytes()
    cases = {
        "stride0.pth": (_tensor_pkl(1, (2**31,), (0,)), [("0", one)], zipfile.ZIP_STORED, "more elements than"),
        "claims.pth": (_tensor_pkl(2**34, (4,), (1,)), [("0", one)], zipfile.ZIP_STORED,
                       "does not match expected size" if prefer_torch else "claims 17179869184 elements; its entry"),
        "bomb.pth": (_tensor_pkl(2**24, (2**24,), (1,)), [("0", bytes(4 << 24))], zipfile.ZIP_DEFLATED, "zip bomb"),
        "deep.pth": (b"\x80\x02}X\x01\x00\x00\x00w" + b"]" * 50_000 + b"a" * 49_999 + b"s.", [], zipfile.ZIP_STORED,
                     "nested deeper than 100"),
    }
    for name, (pkl, entries, compress, what) in cases.items():
        path = _zip_checkpoint(tmp_path / name, pkl, entries, compress)
        with pytest.raises(TorchCheckpointError, match=f"{name}.*{what}"):
            load_state_dict(path, prefer_torch=prefer_torch)
    legacy = tmp_path / "legacy_claims.pth"  # the legacy layout: a u64 count before each storage's bytes
    legacy.write_bytes(_legacy({"keys": []}) + struct.pack("<q", 0))
    torch = pytest.importorskip("torch")
    torch.save({"w": torch.arange(4, dtype=torch.float32)}, legacy, _use_new_zipfile_serialization=False)
    data = legacy.read_bytes()
    tail = struct.pack("<q", 4) + np.arange(4, dtype=np.float32).tobytes()
    legacy.write_bytes(data[: -len(tail)] + struct.pack("<q", 2**34) + tail[8:])
    with pytest.raises(TorchCheckpointError, match="legacy_claims.pth: storage .* claims 17179869184 elements"):
        load_state_dict(legacy, prefer_torch=prefer_torch)


@pytest.mark.parametrize("prefer_torch", [False, True])
def test_a_saved_nn_parameter_loads(tmp_path, prefer_torch):
    torch = pytest.importorskip("torch")
    from largead_jax.models.torch_checkpoint import load_state_dict

    w = torch.nn.Parameter(torch.arange(6, dtype=torch.float32).reshape(2, 3))
    for zipped in (True, False):
        path = tmp_path / f"p{zipped}.pth"
        torch.save({"w": w, "b": torch.zeros(3)}, path, _use_new_zipfile_serialization=zipped)
        sd = load_state_dict(path, prefer_torch=prefer_torch)
        np.testing.assert_array_equal(sd["w"], np.arange(6, dtype=np.float32).reshape(2, 3))
        assert sd["b"].shape == (3,)
