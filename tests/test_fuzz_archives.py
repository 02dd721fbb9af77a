"""Forged archives: ``info``, ``estimate`` and ``fit`` give exit 0, or 2 with one line; never more.

Hypothesis starts from a real small archive (the smoke protocol, recorded
once), copies it and forges it: attributes replaced by arrays, text, NaN,
huge integers, null dataspaces (h5py.Empty) or values of the wrong type, or
deleted; channels replaced by 2-D, compound, text, empty, null, wrong-length,
unallocated or virtual ones of 10^12 values; samples replaced (reversed
time, zeros, NaN, 1e300, infinity); groups deleted; hard-link loops;
external links, soft links, external storage. Whatever it makes, each command
returns 0 or 2 with one ``error:`` line, raises nothing, and nobody opens the
files outside it (watched with inotify: a regular file and a FIFO that every
outside reference points at).
"""

from __future__ import annotations

import contextlib
import io
import shutil

import h5py
import numpy as np
import pytest
from helpers import PROTOCOLS, bounded
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from test_hdf5_safety import outside

from sysid_jms.acquisition import CHANNELS, SimulatedRig
from sysid_jms.archive import read_info, record_sweep
from sysid_jms.cli import main
from sysid_jms.excitation import load_protocol

ROOT_ATTRS = (
    "format",
    "schema_version",
    "complete",
    "abort_reason",
    "imported",
    "protocol_name",
    "protocol_sha256",
    "alpha",
    "sample_rate_hz",
    "n_steps_planned",
    "seed",
    "rig_kind",
    "created_utc",
    "software_version",
)
STEP_ATTRS = (
    "index",
    "frequency_hz",
    "amplitude_mps",
    "n_samples",
    "n_ramp",
    "measure_start",
    "n_measure",
    "flags",
    "complete",
)
VALUES = (
    np.arange(3.0),
    np.array([1.5]),
    "text",
    "[1, 2]",
    '{"a": 1}',
    "[]",
    b"\xff\xfe",
    np.nan,
    np.inf,
    -1e-300,
    1e308,
    0,
    -5,
    2**62,
    np.uint64(2**64 - 1),
    True,
    np.zeros(1, dtype=[("a", "f8")])[0],
    h5py.Empty("f8"),  # a null dataspace: no value, no shape
    None,  # delete the attribute
)
DATASETS = (
    "2-D",
    "compound",
    "text",
    "empty",
    "null",
    "short",
    "integers",
    "scalar",
    "group",
    "unallocated",
    "virtual",
    "external storage",
    "external link",
    "soft link",
)
SAMPLES = ("reversed", "zeros", "nan", "1e300", "inf", "tiny", "constant")
GROUPS = ("steps", "rig", "protocol", "nominal_parameters", "steps/0000", "steps/0003")
LOOPS = ("into a step", "named like a step", "a step is the root", "onto itself")


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fuzz")
    path = folder / "base.h5"
    record_sweep(load_protocol(PROTOCOLS / "smoke.toml"), path, rig=SimulatedRig(seed=1), seed=1)
    sentinel = folder / "outside.bin"
    sentinel.write_bytes(np.linspace(0.0, 1.0, 100_000).tobytes())
    sizes = [s.n_samples for s in read_info(path).steps]
    return {"archive": path, "sentinel": sentinel, "fifo": folder / "outside.fifo", "n": sizes}


mutation = st.one_of(
    st.tuples(st.just("root"), st.sampled_from(ROOT_ATTRS), st.sampled_from(VALUES)),
    st.tuples(
        st.just("step"),
        st.tuples(st.integers(0, 4), st.sampled_from(STEP_ATTRS)),
        st.sampled_from(VALUES),
    ),
    st.tuples(
        st.just("dataset"),
        st.tuples(st.integers(0, 4), st.sampled_from(CHANNELS)),
        st.sampled_from(DATASETS),
    ),
    st.tuples(
        st.just("samples"),
        st.tuples(st.integers(0, 4), st.sampled_from(CHANNELS)),
        st.sampled_from(SAMPLES),
    ),
    st.tuples(st.just("delete"), st.sampled_from(GROUPS), st.none()),
    st.tuples(st.just("loop"), st.sampled_from(LOOPS), st.none()),
)


def forge(f, mutation, outside_files, sizes):
    """Apply one forgery to an open archive; one that no longer applies is skipped."""
    kind, target, how = mutation
    sentinel, fifo = outside_files
    if kind == "root":
        if how is None:
            f.attrs.pop(target, None)
        else:
            f.attrs[target] = how
        return
    if kind in ("delete", "loop"):
        if kind == "delete":
            del f[target]
        elif target == "into a step":
            f["steps/0001/up"] = f["steps"]
        elif target == "named like a step":
            f["steps/0007"] = f["steps"]
        elif target == "a step is the root":
            del f["steps/0002"]
            f["steps/0002"] = f
        else:
            f["rig/again"] = f["rig"]
        return
    index, name = target
    group = f[f"steps/{index:04d}"]
    if kind == "step":
        if how is None:
            group.attrs.pop(name, None)
        else:
            group.attrs[name] = how
        return
    n = sizes[index]  # as recorded (a forgery may have changed the step's datasets)
    if kind == "samples":
        if not isinstance(group[name], h5py.Dataset) or group[name].shape != (n,):
            return  # an earlier forgery replaced it
        data = group[name][()]
        with np.errstate(all="ignore"):
            data = {
                "reversed": lambda: data[::-1],
                "zeros": lambda: np.zeros(n),
                "nan": lambda: np.full(n, np.nan),
                "1e300": lambda: data * 1e300,
                "inf": lambda: np.full(n, np.inf),
                "tiny": lambda: data * 1e-300,
                "constant": lambda: np.full(n, 3.0),
            }[how]()
        group[name][...] = data
        return
    del group[name]
    if how == "2-D":
        group.create_dataset(name, data=np.zeros((n, 2)))
    elif how == "compound":
        group.create_dataset(name, data=np.zeros(n, dtype=[("a", "f8"), ("b", "i4")]))
    elif how == "text":
        group.create_dataset(name, data=np.array(["x"] * 3, dtype=h5py.string_dtype()))
    elif how == "empty":
        group.create_dataset(name, shape=(0,), dtype="f8")
    elif how == "null":  # h5py.Empty: a null dataspace (its shape is None)
        group.create_dataset(name, data=h5py.Empty("f8"))
    elif how == "short":
        group.create_dataset(name, data=np.zeros(n - 1))
    elif how == "integers":
        group.create_dataset(name, data=np.arange(n))
    elif how == "scalar":
        group.create_dataset(name, data=1.0)
    elif how == "group":
        group.create_group(name)
    elif how == "unallocated":  # claims 10^7 values (the most a step holds), stores none
        group.create_dataset(name, shape=(10**7,), dtype="f8", chunks=(2**20,))
        group.attrs["n_samples"] = 10**7
    elif how == "virtual":  # 10^12 values from outside
        layout = h5py.VirtualLayout(shape=(10**12,), dtype="f8")
        layout[:] = h5py.VirtualSource(str(fifo), "x", shape=(10**12,))
        group.create_virtual_dataset(name, layout, fillvalue=0.0)
        group.attrs["n_samples"] = 10**12
    elif how == "external storage":
        group.create_dataset(name, shape=(n,), dtype="f8", external=[(str(sentinel), 0, 8 * n)])
    elif how == "external link":
        group[name] = h5py.ExternalLink(str(sentinel), "/x")
    else:
        group[name] = h5py.SoftLink(f"/steps/0000/{name}")


def forged_copy(base, folder, mutations):
    path = folder / "forged.h5"
    shutil.copyfile(base["archive"], path)
    with h5py.File(path, "r+") as f:
        for m in mutations:
            with contextlib.suppress(
                KeyError, ValueError, TypeError, RuntimeError, OSError, IndexError, AttributeError
            ):
                forge(f, m, (base["sentinel"], base["fifo"]), base["n"])
    return path


def run(argv):
    """Run the CLI in-process; return its exit code and stderr. It must not raise."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = main([str(a) for a in argv])
    except BaseException as exc:  # anything escaping is the failure under test
        pytest.fail(f"{argv[0]} raised {type(exc).__name__}: {exc}")
    return code, err.getvalue()


def check(argv, mutations):
    code, err = run(argv)
    lines = err.strip().splitlines()
    assert "Traceback" not in err, (mutations, err)
    if code == 0:
        return
    assert code == 2, (mutations, code, err)
    errors = [line for line in lines if line.startswith("error: ")]
    assert len(errors) == 1 and errors == lines[-1:], (mutations, err)


@contextlib.contextmanager
def watched(base):
    with outside(base["sentinel"]) as file_watch:
        base["fifo"].unlink(missing_ok=True)
        with outside(base["fifo"], fifo=True) as fifo_watch:
            yield
            assert fifo_watch.events() == 0, "the FIFO outside the archive was opened"
        assert file_watch.events() == 0, "the file outside the archive was opened"


#: Always tried: every way of pointing outside (and a dataset that claims 10^8 values).
ALWAYS = [
    [("dataset", (i, channel), how)]
    for i, (channel, how) in enumerate(
        [
            ("tension_n", "external storage"),
            ("time_s", "external link"),
            ("position_m", "virtual"),
            ("command_mps", "soft link"),
            ("tension_n", "unallocated"),
        ]
    )
]
#: ... and null dataspaces (h5py.Empty, whose shape is None), where a channel and attributes belong.
ALWAYS += [
    [("dataset", (1, "time_s"), "null")],
    [("root", "alpha", h5py.Empty("f8")), ("step", (2, "n_samples"), h5py.Empty("f8"))],
]


def always(test):
    for mutations in ALWAYS:
        test = example(mutations=mutations)(test)
    return test


@pytest.mark.slow
@settings(max_examples=60, suppress_health_check=[HealthCheck.function_scoped_fixture])
@always
@given(mutations=st.lists(mutation, min_size=1, max_size=3))
def test_info_and_estimate_on_forged_archives(base, tmp_path_factory, mutations):
    folder = tmp_path_factory.mktemp("forged")
    path = forged_copy(base, folder, mutations)  # forging may itself touch the outside files
    with watched(base), bounded(60):
        check(["info", path], mutations)
        check(["info", path, "--json"], mutations)
        check(["estimate", path, "--out", folder / "frf.csv"], mutations)


@pytest.mark.slow
@settings(max_examples=8, suppress_health_check=[HealthCheck.function_scoped_fixture])
@example(mutations=ALWAYS[0])
@given(mutations=st.lists(mutation, min_size=1, max_size=2))
def test_fit_on_forged_archives(base, tmp_path_factory, mutations):
    folder = tmp_path_factory.mktemp("forged")
    path = forged_copy(base, folder, mutations)  # forging may itself touch the outside files
    with watched(base), bounded(120):
        check(["fit", path, "--out", folder / "FIT.json"], mutations)
