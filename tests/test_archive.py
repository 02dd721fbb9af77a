"""The HDF5 archive: schema, plain content, refusal to overwrite, resume, kill -9, full disks.

Crash tests run sweeps in children forked from one prepared interpreter (the
``forker`` fixture, tests/forker.py: importing sysid_jms takes seconds, forking a
millisecond), each running ``sysid_jms.cli.main`` as ``python -m sysid_jms``
would, killed with SIGKILL at random moments, or under RLIMIT_FSIZE (CPython
ignores SIGXFSZ, so writes beyond the limit fail with EFBIG, as on a full disk).
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import time

import h5py
import numpy as np
import pytest
from helpers import PROTOCOLS, ROOT, protocol_text

from sysid_jms.acquisition import CHANNELS, Recording, SimulatedRig
from sysid_jms.archive import (
    SCHEMA_VERSION,
    ArchiveWriter,
    being_written,
    iter_steps,
    read_info,
    read_step,
    record_sweep,
)
from sysid_jms.cli import main
from sysid_jms.exceptions import ArchiveError, SafetyAbort
from sysid_jms.excitation import build_sequence, load_protocol, parse_protocol

SMOKE = PROTOCOLS / "smoke.toml"


@pytest.fixture(scope="module")
def smoke_archive(tmp_path_factory):
    path = tmp_path_factory.mktemp("arch") / "smoke.h5"
    record_sweep(load_protocol(SMOKE), path, rig=SimulatedRig(seed=5), seed=5)
    return path


def test_archive_holds_protocol_parameters_and_every_step(smoke_archive):
    info = read_info(smoke_archive)
    assert info.complete and info.abort_reason is None
    assert info.schema_version == SCHEMA_VERSION and info.seed == 5
    assert info.alpha == 1.5 and info.sample_rate_hz == 5000.0
    seq = build_sequence(load_protocol(SMOKE))
    assert [s.frequency_hz for s in info.steps] == [s.frequency_hz for s in seq.steps]
    assert [s.n_samples for s in info.steps] == [s.n_samples for s in seq.steps]
    rec = SimulatedRig(seed=5).play(seq, 2)
    data = read_step(smoke_archive, 2)
    for ch in CHANNELS:
        assert np.array_equal(data[ch], getattr(rec, ch)), ch
    with h5py.File(smoke_archive, "r") as f:
        assert f["protocol"][()].decode() == SMOKE.read_text()
        assert f["nominal_parameters"].attrs["k_ag"] == 13700.0
        assert json.loads(f["rig"].attrs["description"])["specimen_name"] == "elbow_mech"
        assert f.attrs["created_utc"].endswith("+00:00")
        ds = f["steps/0002/tension_n"]
        assert ds.dtype == np.float64 and ds.attrs["units"] == "N"
        assert ds.compression == "gzip" and ds.fletcher32


def test_archive_holds_nothing_but_numbers_and_text(smoke_archive):
    plain = (str, bytes, int, float, bool, np.integer, np.floating, np.bool_)

    def visit(name, obj):
        for value in obj.attrs.values():
            assert isinstance(value, plain), (name, type(value))
        if isinstance(obj, h5py.Dataset):
            assert obj.dtype.kind in "fiub" or h5py.check_string_dtype(obj.dtype), name

    with h5py.File(smoke_archive, "r") as f:
        f.visititems(visit)


def test_refuses_to_overwrite_and_leaves_the_file_untouched(smoke_archive, tmp_path, capsys):
    before = smoke_archive.read_bytes()
    code = main(["sweep", str(SMOKE), "--out", str(smoke_archive)])
    assert code == 2 and "refusing to overwrite" in capsys.readouterr().err
    assert smoke_archive.read_bytes() == before
    with pytest.raises(ArchiveError, match="already complete"):
        record_sweep(load_protocol(SMOKE), smoke_archive, rig=SimulatedRig(), resume=True)
    assert smoke_archive.read_bytes() == before
    other = tmp_path / "other.h5"
    other.write_bytes(b"not hdf5 at all")
    assert main(["info", str(other)]) == 2
    assert "not a readable HDF5 file" in capsys.readouterr().err
    assert other.read_bytes() == b"not hdf5 at all"


def test_info_json(smoke_archive, capsys):
    assert main(["info", str(smoke_archive), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    for key in ("schema_version", "complete", "alpha", "sample_rate_hz", "steps", "abort_reason"):
        assert key in d
    assert d["complete"] is True and d["abort_reason"] is None
    assert [set(s) >= {"frequency_hz", "n_samples", "flags"} for s in d["steps"]] == [True] * 5


def test_safety_abort_is_archived_and_reported(tmp_path, capsys):
    text = protocol_text(pretension=40.0, tension=10.0, max_tension=55.0).replace(
        "[limits]\n", "[limits]\nmax_agonist_tension_n = 200.0\n"
    )  # the measured tension's limit is the one tested (the agonist's is its own, above)
    protocol_file = tmp_path / "tight.toml"
    protocol_file.write_text(text)
    rig = SimulatedRig()
    stiff = rig.specimen.replace(
        k_ant=3 * rig.specimen.k_ant, k_ag=3 * rig.specimen.k_ag, k_theta=3 * rig.specimen.k_theta
    )
    out = tmp_path / "abort.h5"
    with pytest.raises(SafetyAbort, match="max_tension_n 55 N"):
        record_sweep(parse_protocol(text), out, rig=SimulatedRig(specimen=stiff))
    info = read_info(out)
    assert not info.complete and "max_tension_n" in info.abort_reason
    with h5py.File(out, "r") as f:
        assert "abort" in f and f["abort"].attrs["reason"].startswith("tension")
        cmd = f["abort/command_mps"][()]
        assert abs(cmd[-1]) < 1e-3 * np.max(np.abs(cmd))
    with pytest.raises(ArchiveError, match="safety abort"):
        record_sweep(parse_protocol(text), out, rig=SimulatedRig(), resume=True)


def test_cli_sweep_abort_exits_3_with_one_line(tmp_path, capsys):
    # the specimen is undamped (Table I) while the nominal model is damped: at its
    # low-frequency pole the tension swings far beyond what was planned
    text = protocol_text(pretension=30.0, tension=6.0, max_tension=38.0, freqs="[3.0, 11.65]")
    text += '\n[rig]\nkind = "sim"\nspecimen = "table1"\n'
    protocol_file = tmp_path / "tight.toml"
    protocol_file.write_text(text)
    out = tmp_path / "run.h5"
    code = main(["sweep", str(protocol_file), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 3
    assert err[-1].startswith("error: sweep aborted in step ") and "ramped down" in err[-1]
    assert "Traceback" not in "".join(err)
    assert read_info(out).abort_reason


def snapshot(path):
    """Bytes and attributes of every completed step."""
    out = {}
    with h5py.File(path, "r") as f:
        for name, group in f["steps"].items():
            if not group.attrs.get("complete", False):
                continue
            out[name] = (
                {k: (v.tobytes() if hasattr(v, "tobytes") else v) for k, v in group.attrs.items()},
                {ch: group[ch][()].tobytes() for ch in CHANNELS},
            )
    return out


def test_kill_9_mid_sweep_then_info_and_resume(forker, tmp_path):
    """A sweep process killed after a few of its 24 steps, read while it writes, resumed.

    The sweep runs in a child forked from the prepared interpreter (``forker``),
    as ``python -m sysid_jms sweep`` would run it, at 40 times real time.
    """
    out = tmp_path / "run.h5"
    protocol = PROTOCOLS / "elbow_fe_decoupled.toml"
    pid = forker.start(["sweep", protocol, "--out", out, "--seed", "11", "--speed", "40"])
    seen = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # read the archive as it is written: a few steps
            if out.exists():
                live = read_info(out)
                seen.append((len(live.steps), live.being_written))
                if len(live.steps) >= 3:
                    break
            assert not forker.ended(), "sweep ended before it could be killed"
            time.sleep(0.05)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
        code, _ = forker.wait()
    assert code == -signal.SIGKILL  # killed, not ended
    assert seen and all(busy for _, busy in seen), "a sweep holds its archive's write lock"
    assert [n for n, _ in seen] == sorted(n for n, _ in seen)
    info = read_info(out)  # the killed file opens
    assert not info.complete and info.abort_reason is None and not info.being_written
    done = len(info.steps)
    assert 1 <= done < 24
    before = snapshot(out)
    assert len(before) == done
    assert main(["sweep", str(protocol), "--out", str(out), "--resume"]) == 0
    after = snapshot(out)
    info = read_info(out)
    assert info.complete and len(info.steps) == 24 and info.seed == 11
    for name, value in before.items():
        assert after[name] == value, f"completed step {name} changed on resume"
    # the resumed steps are those an uninterrupted sweep would have recorded
    seq = build_sequence(load_protocol(protocol))
    last = SimulatedRig(seed=11).play(seq, 23)
    assert np.array_equal(read_step(out, 23)["tension_n"], last.tension_n)


def test_readme_sweep_produces_a_complete_archive(tmp_path, capsys):
    out = tmp_path / "run.h5"
    code = main(["sweep", str(PROTOCOLS / "elbow_fe_decoupled.toml"), "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "complete, 24 steps" in captured.out
    assert main(["info", str(out), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    freqs = [s["frequency_hz"] for s in d["steps"]]
    assert d["complete"] and len(freqs) >= 20
    assert min(freqs) == pytest.approx(1.0) and max(freqs) == pytest.approx(80.0)


def test_unknown_rig_and_bad_seed_are_clean_errors(tmp_path, capsys):
    out = tmp_path / "x.h5"
    assert main(["sweep", str(SMOKE), "--out", str(out), "--rig", "usb"]) == 2
    assert "unknown rig 'usb'" in capsys.readouterr().err
    assert main(["sweep", str(SMOKE), "--out", str(out), "--seed", "-1"]) == 2
    assert not out.exists()


@pytest.mark.parametrize("name", ["elbow_fe_dedicated_example", "elbow_fe_decoupled_example"])
def test_shipped_example_archives_still_read(name):
    """The archives in data/ are fixtures of the schema: they must keep reading."""
    from sysid_jms.frf import estimate_archive

    path = ROOT / "data" / f"{name}.h5"
    info = read_info(path)
    assert info.complete and info.schema_version == 1 and len(info.steps) == 16
    tension, position = estimate_archive(path)
    assert tension.ok.all() and position.ok.all()


# -- abort kind, being written, resume refusals ---------------------------------------------


def a_stop(kind):
    """A recording of a stopped step, and its step."""
    seq = build_sequence(load_protocol(SMOKE))
    rec = SimulatedRig(seed=1).play(seq, 0)
    stopped = Recording(
        **{
            **rec.__dict__,
            "abort_reason": "tension 1 N over",
            "abort_index": 10,
            "abort_kind": kind,
        }
    )
    return seq.steps[0], stopped


def new_writer(path):
    return ArchiveWriter.create(
        path, protocol=load_protocol(SMOKE), n_steps=5, rig_description={"kind": "sim"}, seed=1
    )


@pytest.mark.parametrize("kind", ["limit", "fault"])
def test_abort_kind_is_recorded_and_old_archives_read_as_limit(tmp_path, kind, capsys):
    path = tmp_path / "stopped.h5"
    step, rec = a_stop(kind)
    with new_writer(path) as w:
        w.write_abort(step, rec)
    info = read_info(path)
    assert info.abort_kind == kind and info.abort_reason == "step 0: tension 1 N over"
    assert main(["info", str(path), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["abort_kind"] == kind and d["being_written"] is False
    cause = "a rig fault" if kind == "fault" else "a safety abort"
    with pytest.raises(ArchiveError, match=cause):
        ArchiveWriter.resume(path, protocol=load_protocol(SMOKE))
    with h5py.File(path, "r+") as f:  # as written before the kind was recorded
        del f["abort"].attrs["kind"]
    assert read_info(path).abort_kind == "limit"
    assert read_info(ROOT / "data" / "elbow_fe_dedicated_example.h5").abort_kind is None


def test_a_second_writer_is_refused_while_one_writes(tmp_path):
    path = tmp_path / "busy.h5"
    with new_writer(path):
        assert being_written(path) and read_info(path).being_written
        with pytest.raises(ArchiveError, match="being written by another process"):
            ArchiveWriter.resume(path, protocol=load_protocol(SMOKE))
        with pytest.raises(ArchiveError, match="already exists; refusing to overwrite it"):
            new_writer(path)  # a zero-step archive, but someone is writing it
    assert not being_written(path) and not being_written(tmp_path / "missing.h5")
    writer, first = ArchiveWriter.resume(path, protocol=load_protocol(SMOKE))
    writer.close()
    assert first == 0


def test_resume_refuses_a_symlink(tmp_path):
    real = tmp_path / "real.h5"
    new_writer(real).close()
    link = tmp_path / "link.h5"
    link.symlink_to(real)
    with pytest.raises(ArchiveError, match="symbolic link"):
        ArchiveWriter.resume(link, protocol=load_protocol(SMOKE))


# -- stubs: what a kill before the first step leaves; a new sweep replaces only those ----------


def unflushed_stub(path, *, datasets):
    """The bytes a kill within milliseconds of ``h5py.File(path, "x")`` left (the old creation)."""
    scratch = path.with_name("scratch.h5")
    f = h5py.File(scratch, "x")
    for key in ("format", "schema_version", "created_utc", "complete"):
        f.attrs[key] = "x"
    if datasets:
        f.create_dataset("protocol", data=SMOKE.read_text(), dtype=h5py.string_dtype())
        f.create_group("steps")
    path.write_bytes(scratch.read_bytes())  # what is on disk before the first flush
    f.close()
    scratch.unlink()


@pytest.mark.parametrize(
    "stub", ["empty file", "bare superblock", "unflushed header", "zero steps", "cut first step"]
)
def test_a_stub_is_replaced_by_a_new_sweep(tmp_path, stub):
    path = tmp_path / "run.h5"
    if stub == "empty file":
        path.write_bytes(b"")
    elif stub in ("bare superblock", "unflushed header"):
        unflushed_stub(path, datasets=stub == "unflushed header")
        with pytest.raises(ArchiveError):
            read_info(path)  # it does not open
    else:
        w = new_writer(path)
        if stub == "cut first step":
            w._f["steps"].create_group("0000").create_dataset("time_s", data=np.arange(9.0))
            w._h.flush()
        w.close()
        assert read_info(path).steps == ()
    record_sweep(load_protocol(SMOKE), path, rig=SimulatedRig(seed=2), seed=2)
    info = read_info(path)
    assert info.complete and len(info.steps) == 5 and info.seed == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.h5"]


def test_anything_else_is_never_replaced(smoke_archive, tmp_path):
    cases = {}
    cases["complete.h5"] = smoke_archive.read_bytes()
    cases["words.h5"] = b"precious notes" * 100
    one = tmp_path / "one.h5"  # one completed step, then killed
    with new_writer(one) as w:
        seq = build_sequence(load_protocol(SMOKE))
        w.write_step(seq.steps[0], SimulatedRig(seed=1).play(seq, 0))
    cases["one.h5"] = one.read_bytes()
    stopped = tmp_path / "stopped.h5"  # stopped in its first step: it records why
    with new_writer(stopped) as w:
        w.write_abort(*a_stop("limit"))
    cases["stopped.h5"] = stopped.read_bytes()
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = np.arange(3.0)
    cases["other.h5"] = other.read_bytes()
    big = tmp_path / "big.h5"  # looks unflushed, but too large to hold nothing
    unflushed_stub(big, datasets=False)
    cases["big.h5"] = big.read_bytes() + bytes(100_000)
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
    empty = tmp_path / "empty.h5"
    empty.write_bytes(b"")
    (tmp_path / "link.h5").symlink_to(empty)  # a symlink, even to a stub
    (tmp_path / "folder.h5").mkdir()
    for name in [*cases, "link.h5", "folder.h5"]:
        with pytest.raises(ArchiveError, match="already exists; refusing to overwrite it"):
            record_sweep(load_protocol(SMOKE), tmp_path / name, rig=SimulatedRig())
        if name in cases:
            assert (tmp_path / name).read_bytes() == cases[name], name
    assert (tmp_path / "link.h5").is_symlink() and empty.read_bytes() == b""
    assert not list(tmp_path.glob(".*"))


def test_a_stub_that_changes_while_being_replaced_is_put_back(tmp_path, monkeypatch):
    from sysid_jms.archive import _stub

    path = tmp_path / "run.h5"
    path.write_bytes(b"")
    answers = iter(["an empty file", None])  # a stub when checked; not any more once moved
    monkeypatch.setattr(_stub, "stub_reason", lambda p: next(answers))
    with pytest.raises(ArchiveError, match="already exists; refusing to overwrite it"):
        new_writer(path)
    assert path.exists() and path.read_bytes() == b""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.h5"]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted sweep of seed 3, and its channels."""
    path = tmp_path_factory.mktemp("ref") / "ref.h5"
    record_sweep(load_protocol(SMOKE), path, rig=SimulatedRig(seed=3), seed=3)
    return {s.index: read_step(path, s.index) for s in read_info(path).steps}


def same_as(path, reference):
    info = read_info(path)
    assert info.complete and [s.index for s in info.steps] == sorted(reference)
    for index, channels in reference.items():
        data = read_step(path, index)
        for ch in CHANNELS:
            assert np.array_equal(data[ch], channels[ch]), (path, index, ch)


@pytest.mark.slow
def test_kill_9_at_random_moments_leaves_archives_that_open_and_resume(
    forker, reference, tmp_path, capsys
):
    sweep = ["sweep", SMOKE, "--seed", "3", "--speed", "40", "--out"]
    began = time.monotonic()
    code, log = forker.run([*sweep, tmp_path / "whole.h5"])
    length = time.monotonic() - began
    assert code == 0, log
    same_as(tmp_path / "whole.h5", reference)
    rng = random.Random(20261216)
    outcomes = []
    for trial in range(15):
        folder = tmp_path / f"trial{trial}"
        folder.mkdir()
        out = folder / "run.h5"
        pid = forker.start([*sweep, out])
        if trial % 3 == 0:  # within milliseconds of the archive's creation
            deadline = time.monotonic() + 60
            while not any(folder.iterdir()) and time.monotonic() < deadline:
                time.sleep(0.0002)
            time.sleep(rng.uniform(0.0, 0.06))
        else:
            time.sleep(rng.uniform(0.0, length))
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
        forker.wait()
        if not out.exists():  # killed before publication: at most the private folder is left
            assert all(p.name.startswith(".run.h5.") for p in folder.iterdir())
            outcomes.append("nothing")
            continue
        info = read_info(out)  # every archive that exists opens
        if info.complete:
            outcomes.append("complete")
        elif not info.steps and trial % 2:  # a stub: a new sweep replaces it
            record_sweep(load_protocol(SMOKE), out, rig=SimulatedRig(seed=3), seed=3)
            outcomes.append("replaced")
        else:
            assert main(["sweep", str(SMOKE), "--out", str(out), "--resume"]) == 0
            outcomes.append(f"resumed from {len(info.steps)}")
        same_as(out, reference)
    capsys.readouterr()
    assert any(o.startswith("resumed") for o in outcomes), outcomes


@pytest.mark.slow
def test_a_full_disk_ends_a_sweep_with_one_line_and_keeps_its_steps(forker, reference, tmp_path):
    """Red team: ENOSPC during a sweep ended in a segmentation fault (exit 139)."""
    kept = []
    for limit in (4_000, 600_000, 1_000_000):
        out = tmp_path / f"run{limit}.h5"
        code, log = forker.run(["sweep", SMOKE, "--out", out, "--seed", "3"], fsize=limit)
        errors = [line for line in log.splitlines() if line.startswith("error: ")]
        assert code == 2, (code, log)  # not -11 (SIGSEGV), not a traceback
        assert "Traceback" not in log and len(errors) == 1, log
        assert f"cannot write archive '{out}': File too large" in errors[0]
        if not out.exists():  # the header did not fit: nothing was published
            assert limit == 4_000 and not list(tmp_path.glob(f".{out.name}*"))
            continue
        info = read_info(out)
        assert f"(it keeps {len(info.steps)} completed step" in errors[0]
        kept.append(len(info.steps))
        for step in info.steps:
            data = read_step(out, step.index)
            assert all(np.array_equal(data[ch], reference[step.index][ch]) for ch in CHANNELS)
        code, log = forker.run(["sweep", SMOKE, "--out", out, "--resume"])
        assert code == 0, log
        same_as(out, reference)
    assert kept == sorted(kept) and kept[-1] >= 1


@pytest.mark.slow
@pytest.mark.parametrize("what", ["import", "estimate csv", "estimate h5"])
def test_a_full_disk_fails_imports_and_frf_files_with_one_line(
    forker, smoke_archive, tmp_path, what
):
    if what == "import":
        import pandas as pd

        frames = [
            pd.DataFrame({k: d[k] for k in ("time_s", "command_mps", "tension_n", "position_m")})
            for _, d in list(iter_steps(smoke_archive))[-2:]  # two short steps
        ]
        src = tmp_path / "rec.csv"
        pd.concat(frames).to_csv(src, index=False)
        out = tmp_path / "imported.h5"
        argv = ["import", src, "--alpha", "1.5", "--out", out]
    else:
        out = tmp_path / ("frf.csv" if what == "estimate csv" else "frf.h5")
        argv = ["estimate", smoke_archive, "--out", out]
    code, log = forker.run(argv, fsize=2_000)
    errors = [line for line in log.splitlines() if line.startswith("error: ")]
    assert code == 2 and len(errors) == 1 and "Traceback" not in log, log
    assert "File too large" in errors[0] and str(out) in errors[0]
    assert not out.exists() and not list(tmp_path.glob(".*partial"))
    code, log = forker.run(argv)
    assert code == 0 and out.exists(), log


def test_a_failed_write_breaks_the_writer_once_and_keeps_the_steps(tmp_path, monkeypatch):
    """Any write error (here EBADF from a read-only descriptor, as EROFS would be) is one line."""
    path = tmp_path / "run.h5"
    seq = build_sequence(load_protocol(SMOKE))
    rig = SimulatedRig(seed=1)
    w = new_writer(path)
    w.write_step(seq.steps[0], rig.play(seq, 0))
    readonly = os.open(path, os.O_RDONLY)
    os.dup2(readonly, w._h.fd)  # from now on every write fails
    os.close(readonly)
    with pytest.raises(ArchiveError) as failed:
        w.write_step(seq.steps[1], rig.play(seq, 1))
    assert str(failed.value).endswith("(it keeps 1 completed step)")
    assert len(str(failed.value).splitlines()) == 1
    with pytest.raises(ArchiveError, match="it keeps 1 completed step"):
        w.finish()  # broken: refused at once, no second error from HDF5
    w.close()
    w.close()
    info = read_info(path)
    assert [s.index for s in info.steps] == [0] and not info.complete


def test_the_sweep_command_replaces_a_stub_and_refuses_the_rest(smoke_archive, tmp_path, capsys):
    stub = tmp_path / "stub.h5"
    stub.write_bytes(b"")  # what a kill before HDF5 wrote its superblock left
    assert main(["sweep", str(SMOKE), "--out", str(stub), "--seed", "4"]) == 0
    assert read_info(stub).complete and read_info(stub).seed == 4
    capsys.readouterr()
    assert main(["sweep", str(SMOKE), "--out", str(stub)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "already exists; refusing to overwrite it" in err[0]


def test_archives_are_created_and_resumed_on_a_file_system_without_locks(tmp_path, monkeypatch):
    """NFS without a lock daemon answers flock with ENOLCK: creation goes on, as resume does."""
    import errno
    import fcntl

    def no_locks(fd, operation):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(fcntl, "flock", no_locks)
    path = tmp_path / "run.h5"
    protocol = load_protocol(SMOKE)
    seq = build_sequence(protocol)
    with new_writer(path) as w:
        w.write_step(seq.steps[0], SimulatedRig(seed=1).play(seq, 0))
    writer, first = ArchiveWriter.resume(path, protocol=protocol)
    writer.close()
    assert first == 1 and not being_written(path)
    record_sweep(protocol, tmp_path / "whole.h5", rig=SimulatedRig(seed=1), seed=1)
    assert read_info(tmp_path / "whole.h5").complete


def test_a_torn_read_of_an_archive_being_written_is_retried(smoke_archive, monkeypatch):
    # A reader that catches a live archive mid-flush sees a torn structure: retried while
    # the file is being written, and only then (a file at rest fails at once, as it is).
    import sysid_jms.archive.reader as reader

    real, calls = reader._read, []

    def torn_once(f, path):
        calls.append(path)
        if len(calls) == 1:
            raise ArchiveError(f"archive {str(path)!r} is damaged: Link visitation failed")
        return real(f, path)

    monkeypatch.setattr(reader, "_read", torn_once)
    monkeypatch.setattr(reader, "being_written", lambda path: True)
    assert read_info(smoke_archive).complete and len(calls) == 2
    calls.clear()
    monkeypatch.setattr(reader, "being_written", lambda path: False)
    with pytest.raises(ArchiveError, match="Link visitation failed"):
        read_info(smoke_archive)
    assert len(calls) == 1
