"""A file that appears at the target while a command works is never replaced (no check-then-act).

The red team saw a sweep's archive replaced by a slow import to the same path:
each writer checked that the target was free, worked, then renamed over it.
Here the target is created by "someone else" at the last moment, just before
the writer publishes, and must survive byte for byte.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from helpers import PROTOCOLS

import sysid_jms._files as files
from sysid_jms.acquisition import SimulatedRig
from sysid_jms.archive import import_recording, iter_steps, record_sweep
from sysid_jms.cli import main
from sysid_jms.excitation import load_protocol

PRECIOUS = b"someone else's file, created while the command worked"


@pytest.fixture
def late_arrival(monkeypatch):
    """Make a file appear at the target just before it is published."""
    original = files.publish

    def publish(tmp, target, *, replace=False):
        target.write_bytes(PRECIOUS)
        return original(tmp, target, replace=replace)

    monkeypatch.setattr(files, "publish", publish)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("race")
    archive = d / "native.h5"
    record_sweep(load_protocol(PROTOCOLS / "smoke.toml"), archive, rig=SimulatedRig(seed=2))
    parts = [
        pd.DataFrame({k: data[k] for k in ("time_s", "command_mps", "tension_n", "position_m")})
        for _, data in iter_steps(archive)
    ]
    path = d / "rec.csv"
    pd.concat(parts, ignore_index=True).to_csv(path, index=False)
    return path, archive


def test_an_import_never_replaces_an_archive_made_meanwhile(recording, tmp_path, late_arrival):
    source, _ = recording
    out = tmp_path / "run.h5"
    with pytest.raises(Exception, match="already exists"):
        import_recording(source, alpha=1.5, out=out)
    assert out.read_bytes() == PRECIOUS
    assert [p.name for p in tmp_path.iterdir()] == ["run.h5"]  # no temporary left behind


@pytest.mark.parametrize(
    "argv",
    [
        ["estimate", "{archive}", "--out", "{out}.csv"],
        ["estimate", "{archive}", "--out", "{out}.h5"],
        ["excitation", str(PROTOCOLS / "smoke.toml"), "--out", "{out}.csv"],
        ["sweep", str(PROTOCOLS / "smoke.toml"), "--out", "{out}.h5"],
    ],
    ids=["frf.csv", "frf.h5", "excitation", "sweep"],
)
def test_no_command_replaces_a_file_made_meanwhile(recording, tmp_path, late_arrival, capsys, argv):
    _, archive = recording
    args = [a.format(archive=archive, out=tmp_path / "target") for a in argv]
    target = tmp_path / args[-1].rsplit("/", 1)[-1]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "already exists" in err[0], err
    assert target.read_bytes() == PRECIOUS
    assert sorted(p.name for p in tmp_path.iterdir()) == [target.name]


def test_the_publication_is_a_link_that_fails_on_anything_there(tmp_path):
    # the primitive itself: a symlink, a dangling symlink, a file, a folder at the target
    victim = tmp_path / "victim"
    for kind in ("file", "symlink", "dangling", "folder"):
        target = tmp_path / f"t-{kind}"
        if kind == "file":
            target.write_bytes(PRECIOUS)
        elif kind == "folder":
            target.mkdir()
        else:
            target.symlink_to(victim if kind == "dangling" else tmp_path / "t-file")
        tmp = tmp_path / f"new-{kind}"
        tmp.write_bytes(b"new")
        with pytest.raises(FileExistsError):
            files.publish(tmp, target)
        assert tmp.read_bytes() == b"new" and not victim.exists()
    assert (tmp_path / "t-file").read_bytes() == PRECIOUS
    assert np.all([(tmp_path / f"t-{k}").is_symlink() for k in ("symlink", "dangling")])


def test_folders_publish_without_renameat2_too_and_never_onto_anything(tmp_path, monkeypatch):
    import errno

    def missing(src, dst):
        raise OSError(errno.ENOSYS, "renameat2 is not available")

    monkeypatch.setattr(files, "_renameat2_noreplace", missing)
    (tmp_path / "new").mkdir()
    (tmp_path / "new" / "FIT.json").write_text("{}")
    files.publish(tmp_path / "new", tmp_path / "result")
    assert (tmp_path / "result" / "FIT.json").read_text() == "{}"
    (tmp_path / "again").mkdir()
    with pytest.raises(FileExistsError):  # the result is there: it stays
        files.publish(tmp_path / "again", tmp_path / "result")
    assert (tmp_path / "result" / "FIT.json").exists() and (tmp_path / "again").is_dir()
