"""Hostile release files, crafted here byte by byte, against the real importer.

Every refusal asserts the typed error (ArtifactError / UnsafePickleError / ReleaseImportError)
and that nothing was written: the zoo does not appear, and the release folder, the home folder
and the working directory are unchanged (``conftest.leaves_unchanged``; a BUILD row found after
row 1 was converted leaves the references cache in the home, and is checked without it). The
``skip_bad`` and quoted-table-name cases import the good rows. Memory bombs also assert, with
tracemalloc, that the bomb's allocation never happened.
"""

import collections
import contextlib
import io
import json
import os
import pickle
import re
import sqlite3
import struct
import subprocess
import sys
import tracemalloc
import warnings
import zipfile
import zlib
from pathlib import Path

import pytest
import torch
from conftest import CONTINUOUS, leaves_unchanged, run_python, tree_snapshot

from jumpstart_zoo.errors import ArtifactError, ReleaseImportError, UnsafePickleError
from jumpstart_zoo.importer import pickle_scan, safe_d3, torch_payload
from jumpstart_zoo.importer.release import import_release, quote_identifier
from jumpstart_zoo.importer.safe_d3 import load_d3_algo, read_d3

EXE = str(Path(sys.executable).with_name("jumpstart-zoo"))
GOOD = "demo-invertedpendulum-expert"


# ---------------------------------------------------------------- crafting helpers

def _outer(torch_bytes: bytes, config: str = "{}") -> bytes:
    return pickle.dumps({"torch": torch_bytes, "config": config, "version": "2.8.1"}, protocol=4)


def _parts(real_d3: Path) -> tuple[bytes, str]:
    """(torch payload, config JSON) of a real .d3 file we wrote ourselves."""
    obj = pickle.loads(real_d3.read_bytes())  # our own file, written by d3rlpy just now
    return obj["torch"], obj["config"]


def _zip(entries: dict[str, bytes] | list[tuple[str, bytes]],
         method: int = zipfile.ZIP_STORED) -> bytes:
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # duplicate names on purpose in one case
        with zipfile.ZipFile(buf, "w", method) as z:
            for name, data in (entries.items() if isinstance(entries, dict) else entries):
                z.writestr(name, data)
    return buf.getvalue()


def _rezip(payload: bytes, replace: dict[str, bytes] | None = None,
           method: int = zipfile.ZIP_STORED) -> bytes:
    src = zipfile.ZipFile(io.BytesIO(payload))
    entries = {n: src.read(n) for n in src.namelist()}
    entries.update(replace or {})
    return _zip(entries, method)


class _Ref:
    """Pickles as a torch storage reference (persistent id)."""

    def __init__(self, numel: int, kind: type = torch.FloatStorage):
        self.numel, self.kind = numel, kind


class _Tensor:
    """Pickles as torch's tensor rebuild call, with any size and stride."""

    def __init__(self, ref: _Ref, size: tuple, stride: tuple, offset: int = 0):
        self.args = (ref, offset, size, stride, False, collections.OrderedDict())

    def __reduce__(self):
        return (torch._utils._rebuild_tensor_v2, self.args)


class _Bytearray:
    def __reduce__(self):
        return (bytearray, (10 ** 9,))


class _StatePickler(pickle.Pickler):
    def persistent_id(self, obj):
        if isinstance(obj, _Ref):
            return ("storage", obj.kind, "0", "cpu", obj.numel)
        return None


def _torch_zip(state: object, record: bytes) -> bytes:
    """A torch.save-shaped zip whose data.pkl pickles ``state`` (protocol 2, like torch)."""
    buf = io.BytesIO()
    _StatePickler(buf, protocol=2).dump(state)
    return _zip({"archive/data.pkl": buf.getvalue(), "archive/byteorder": b"little",
                 "archive/data/0": record, "archive/version": b"3\n"})


def _assert_refused(path: Path, exc_type: type, match: str, *, max_peak: int | None = None):
    with leaves_unchanged(path.parent):  # the crafted file's folder, home and cwd
        tracemalloc.start()
        try:
            with pytest.raises(exc_type, match=match) as ei:
                load_d3_algo(path)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
    if max_peak is not None:
        assert peak < max_peak, f"allocated {peak} bytes before refusing"
    assert str(path) in str(ei.value)
    return ei.value


@pytest.fixture(scope="module")
def real(trained, tmp_path_factory):
    """A real BC .d3 written by d3rlpy, and its torch payload and config."""
    path = tmp_path_factory.mktemp("real") / "bc.d3"
    trained[("bc", CONTINUOUS)].algo.save(str(path))
    payload, config = _parts(path)
    return path, payload, config


# ---------------------------------------------------------------- the outer pickle

BOMB = b"\x80\x02cbuiltins\nbytes\nJ\x00\xca\x9a;\x85R."  # bytes(10**9)


@pytest.mark.parametrize("data, match", [
    (BOMB, r"builtins\.bytes"),
    (b"\x80\x04\x8c\x08builtins\x94\x8c\x05bytes\x94\x93J\x00\xca\x9a;\x85R.", r"builtins\.bytes"),
    (b"\x80\x04\x8c\x08builtins\x94\x8c\x05bytes\x94h\x00h\x01\x93J\x00\xca\x9a;\x85R.",
     r"builtins\.bytes"),  # names fetched back from the memo
    (b"\x80\x02cposix\nsystem\nX\x04\x00\x00\x00trueR.", r"posix\.system"),
    (b"\x80\x02}X\x01\x00\x00\x00aK\x01sX\x01\x00\x00\x00bK\x01sb.", "opcode BUILD"),
    (b"\x80\x02)}R.", "opcode REDUCE"),
    (b"(ios\nsystem\nX\x04\x00\x00\x00true.", r"os\.system"),  # INST
    (b"\x80\x02(K\x01o.", "opcode OBJ"),
    (b"\x80\x02)\x81.", "opcode NEWOBJ"),
    (b"\x80\x04)}\x92.", "opcode NEWOBJ_EX"),
    (b"\x80\x02X\x01\x00\x00\x00xQ.", "opcode BINPERSID"),
    (b"Pfoo\n.", "opcode PERSID"),
    (b"\x80\x02\x82\x01.", "opcode EXT1"),
])
def test_code_opcodes_are_refused_unrun(tmp_path, data, match):
    path = tmp_path / "evil.d3"
    path.write_bytes(data)
    err = _assert_refused(path, UnsafePickleError, match, max_peak=1 << 20)  # tmp_path unchanged
    assert "the .d3 file" in err.global_name


def test_reduce_bomb_is_51_bytes_or_less_and_allocates_nothing(tmp_path):
    assert len(BOMB) <= 51
    path = tmp_path / "bomb.d3"
    path.write_bytes(BOMB)
    _assert_refused(path, UnsafePickleError, r"builtins\.bytes", max_peak=1 << 20)


@pytest.mark.parametrize("data, match", [
    (b"\x80\x05\x96\x04\x00\x00\x00\x00\x00\x00\x00abcd.", "unsupported pickle opcode BYTEARRAY8"),
    (b"\x80\x05\x97.", "unsupported pickle opcode NEXT_BUFFER"),
    (b"\x80\x02\xff.", "not a valid pickle"),
    (b"\x80\x02B\x00\x00\x00\x40ab", "not a valid pickle"),  # declares 1 GiB, holds 2 bytes
    (b"\x80\x02}", "not a valid pickle"),  # no STOP
    (b"", "not a valid pickle"),
    (b"\x80\x02]q\x00.", "expected a dict"),
    (pickle.dumps({"torch": b"", "config": "{}", "x": 1}), "expected a dict"),
    (pickle.dumps({"torch": "text", "config": "{}"}), "'torch' must be bytes"),
    (pickle.dumps({"torch": b"x", "config": "{}", "version": 3}), "'version' must be text"),
    (pickle.dumps({"torch": b"PK not a zip", "config": "{}"}), "not a zip archive"),
    (b"\x80\x02L" + b"9" * 5000 + b"L\n.", "not a valid pickle"),  # int digits over the limit
])
def test_malformed_outer_pickles_are_artifact_errors(tmp_path, data, match):
    path = tmp_path / "bad.d3"
    path.write_bytes(data)
    _assert_refused(path, ArtifactError, match)


NEST_CODE = """
import sys
from jumpstart_zoo.errors import ArtifactError
from jumpstart_zoo.importer.safe_d3 import read_d3
for path in sys.argv[1:]:
    try:
        read_d3(path)
    except ArtifactError as exc:
        print(type(exc).__name__, str(exc).split(": ", 1)[1])
"""


def test_deep_nesting_is_refused_not_a_crash(tmp_path):
    """A 190 KB pickle whose dict key is a tuple nested 190,000 deep segfaults CPython's
    unpickler (hashing the key); it must be refused before unpickling, in both pickles."""
    deep = b"\x80\x02}" + b")" + b"\x85" * 190_000 + b"K\x01s."
    outer, inner = tmp_path / "outer.d3", tmp_path / "inner.d3"
    outer.write_bytes(deep)
    inner.write_bytes(_outer(_zip({"archive/data.pkl": deep, "archive/version": b"3\n"})))
    for path, what in ((outer, "the .d3 file"), (inner, "torch payload")):
        with leaves_unchanged(tmp_path) as cwd:
            r = run_python(NEST_CODE, [str(path)], timeout=300, cwd=cwd)
        assert r.returncode == 0, r.stderr[-2000:]
        assert r.stdout.splitlines() == [
            f"ArtifactError {what} nests containers more than 64 deep (at byte 67)"]


def test_memo_index_bomb(tmp_path):
    """9 bytes: LONG_BINPUT 0xFFFFFFFF makes the C unpickler allocate a 64 GiB memo."""
    path = tmp_path / "memo.d3"
    path.write_bytes(b"\x80\x02Nr\xff\xff\xff\xff.")
    _assert_refused(path, ArtifactError, "memo index 4294967295", max_peak=1 << 20)
    path.write_bytes(_outer(_zip({"archive/data.pkl": b"\x80\x02Nr\xff\xff\xff\xff.",
                                  "archive/version": b"3\n"})))
    _assert_refused(path, ArtifactError, "torch payload stores memo index", max_peak=1 << 20)


def test_too_many_opcodes(tmp_path, monkeypatch):
    monkeypatch.setattr(safe_d3, "MAX_D3_OPCODES", 100)
    monkeypatch.setattr(pickle_scan, "MAX_PICKLE_OPCODES", 300)
    long = b"\x80\x02" + b"N0" * 200 + b"}."
    path = tmp_path / "long.d3"
    path.write_bytes(long)
    _assert_refused(path, ArtifactError, "the .d3 file has more than 100 pickle opcodes")
    path.write_bytes(_outer(_zip({"archive/data.pkl": b"\x80\x02" + b"N0" * 400
                                  + b"}.", "archive/version": b"3\n"})))
    _assert_refused(path, ArtifactError, "torch payload has more than 300 pickle opcodes")


def test_size_cap_is_checked_before_reading(tmp_path, real, monkeypatch):
    sparse = tmp_path / "huge.d3"
    with open(sparse, "wb") as f:
        f.truncate(safe_d3.MAX_D3_BYTES + 1)  # sparse: no disk, and no read if refused by stat
    _assert_refused(sparse, ArtifactError, "more than the .*cap; refused unread", max_peak=1 << 20)
    monkeypatch.setattr(safe_d3, "MAX_D3_BYTES", 1000)
    _assert_refused(real[0], ArtifactError, r"is \d+ bytes, more than the 1000-byte cap")
    folder = tmp_path / "dir.d3"
    folder.mkdir()
    _assert_refused(folder, ArtifactError, "not a regular file")


# ---------------------------------------------------------------- the torch payload

def test_deflate_bomb_is_refused_before_inflating(tmp_path, real):
    _, payload, config = real
    src = zipfile.ZipFile(io.BytesIO(payload))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        for name in src.namelist():
            if not name.endswith("/data/0"):
                z.writestr(name, src.read(name), compress_type=zipfile.ZIP_STORED)
        chunk = bytes(1 << 20)
        with z.open("archive/data/0", "w", force_zip64=True) as f:
            for _ in range(200):  # 200 MiB of zeros, deflated
                f.write(chunk)
    path = tmp_path / "bomb.d3"
    path.write_bytes(_outer(buf.getvalue(), config))
    assert path.stat().st_size < 2 << 20
    _assert_refused(path, ArtifactError, r"would inflate .* to 209715200 \(ratio \d+ > 10\); "
                                         "refused unread", max_peak=16 << 20)


def _honest_bomb(content: bytes, zeros_mib: int = 1024) -> bytes:
    """A raw deflate stream that inflates to ``content`` and then goes on with zeros_mib MiB of
    zeros: ``content`` is flushed (full flush: byte-aligned, history reset), then one
    independently compressed MiB of zeros (also full-flushed) is repeated, then a final empty
    block. About 1 KB per MiB of zeros."""
    head = zlib.compressobj(9, zlib.DEFLATED, -zlib.MAX_WBITS)
    stream = head.compress(content) + head.flush(zlib.Z_FULL_FLUSH)
    zeros = zlib.compressobj(9, zlib.DEFLATED, -zlib.MAX_WBITS)
    piece = zeros.compress(bytes(1 << 20)) + zeros.flush(zlib.Z_FULL_FLUSH)
    return stream + piece * zeros_mib + b"\x03\x00"  # 0b011: final fixed-Huffman block, EOB


def _raw_zip(entries: list[tuple[str, int, bytes, int, int]]) -> bytes:
    """A zip written by hand: ``(name, method, raw data, declared size, declared CRC)`` each,
    the same sizes and CRC in the local header and the central directory."""
    out, central = bytearray(), bytearray()
    for name, method, data, size, crc in entries:
        n, offset = name.encode(), len(out)
        out += struct.pack("<4sHHHHHIIIHH", b"PK\x03\x04", 20, 0, method, 0, 0x21, crc,
                           len(data), size, len(n), 0) + n + data
        central += struct.pack("<4sHHHHHHIIIHHHHHII", b"PK\x01\x02", 20, 20, 0, method, 0, 0x21,
                               crc, len(data), size, len(n), 0, 0, 0, 0, 0, offset) + n
    end = struct.pack("<4sHHHHIIH", b"PK\x05\x06", 0, 0, len(entries), len(entries),
                      len(central), len(out), 0)
    return bytes(out + central + end)


def _bombed_payload(payload: bytes, which: str) -> tuple[bytes, str]:
    """The real payload with one entry (``data.pkl`` or the largest tensor record) re-written
    as an honest-looking deflate bomb: its true compressed size, uncompressed size and CRC
    declared, its stream going on to 1 GiB of zeros. Returns ``(zip, entry name)``."""
    src = zipfile.ZipFile(io.BytesIO(payload))
    contents = {n: src.read(n) for n in src.namelist()}  # our own real payload
    records = [n for n in contents if "/data/" in n]
    name = (next(n for n in contents if n.endswith("/data.pkl")) if which == "data.pkl"
            else max(records, key=lambda n: len(contents[n])))
    entries = []
    for n, data in contents.items():
        crc = zlib.crc32(data)
        if n == name:
            entries.append((n, zipfile.ZIP_DEFLATED, _honest_bomb(data), len(data), crc))
        else:
            entries.append((n, zipfile.ZIP_STORED, data, len(data), crc))
    bombed = _raw_zip(entries)
    # the directory is honest: zipfile reads the declared bytes back with the right CRC ...
    info = zipfile.ZipFile(io.BytesIO(bombed)).getinfo(name)
    assert (info.file_size, info.CRC) == (len(contents[name]), zlib.crc32(contents[name]))
    assert info.file_size / info.compress_size < torch_payload.MAX_COMPRESSION_RATIO
    # ... but the stream goes on past them (checked 1 MiB past, not all 1 GiB)
    start = info.header_offset + 30 + len(name)
    more = zlib.decompressobj(-zlib.MAX_WBITS).decompress(
        bombed[start:start + info.compress_size], info.file_size + (1 << 20))
    assert len(more) == info.file_size + (1 << 20) and more[:info.file_size] == contents[name]
    return bombed, name


_PEAK_CHILD = r"""
import re, sys
def hwm_kib():
    return int(re.search(r"VmHWM:\s+(\d+)", open("/proc/self/status").read())[1])
from jumpstart_zoo.env_packages import quiet_banners
quiet_banners()  # as the CLI does first: gym's import banner on stderr is not our error line
import d3rlpy, torch  # what both paths import anyway: loaded before the baseline
from jumpstart_zoo.cli import main
from jumpstart_zoo.importer import convert_row, release
from jumpstart_zoo.importer.safe_d3 import load_d3_algo
base = hwm_kib()
if sys.argv[1] == "load_d3_algo":
    try:
        load_d3_algo(sys.argv[2])
    except Exception as exc:
        print("ERROR", type(exc).__name__, exc)
else:
    sys.argv = ["jumpstart-zoo", "import-jumpstart", *sys.argv[2:]]
    try:
        main()
    except SystemExit as exc:
        print("EXIT", exc.code)
print("GROWTH_KIB", hwm_kib() - base)
"""


@pytest.mark.parametrize("which", ["data.pkl", "tensor record"])
def test_deflate_bomb_behind_an_honest_directory_is_refused_in_bounded_memory(
        tmp_path, trained, which):
    """A 1.3 MB .d3 whose torch zip declares an entry's true sizes and CRC while its deflate
    stream inflates on to 1 GiB: refused (typed error, exit 2, nothing written) by the importer
    CLI and by load_d3_algo, each with peak RSS growth under 100 MB (VmHWM of a child)."""
    db, files = _release(tmp_path, trained, [GOOD_ROW])
    payload, config = _parts(files / "bc.d3")
    bombed, name = _bombed_payload(payload, which)
    (files / "bc.d3").write_bytes(_outer(bombed, config))
    assert (files / "bc.d3").stat().st_size < 2 << 20
    match = f"entry '{name}' inflates past its declared"
    zoo = tmp_path / "zoo"
    for how, args in [("load_d3_algo", [str(files / "bc.d3")]),
                      ("cli", ["--db", str(db), "--files", str(files), "--zoo", str(zoo)])]:
        with leaves_unchanged(tmp_path) as cwd:  # release, (absent) zoo, home, cwd
            proc = run_python(_PEAK_CHILD, [how, *args], timeout=300, cwd=cwd)
        out = proc.stdout.strip().splitlines()
        assert out and out[-1].startswith("GROWTH_KIB"), proc.stdout + proc.stderr
        growth = int(out[-1].split()[1])
        print(f"{which} via {how}: peak RSS growth {growth} KiB")
        assert growth < 100_000, f"{how}: peak RSS grew {growth} KiB"
        if how == "load_d3_algo":
            assert out[0].startswith("ERROR ArtifactError") and match in out[0], proc.stdout
        else:
            assert out[0] == "EXIT 2", proc.stdout + proc.stderr
            lines = proc.stderr.strip().splitlines()
            assert len(lines) == 1 and match in lines[0], proc.stderr
            assert not zoo.exists()


def test_bounded_inflate_refuses_cut_and_trailing_streams(tmp_path, real):
    """The same reader refuses a stream that ends before its declared size and bytes after it."""
    _, payload, config = real
    src = zipfile.ZipFile(io.BytesIO(payload))
    name = next(n for n in src.namelist() if n.endswith("/data.pkl"))
    data = src.read(name)
    deflated = zlib.compressobj(9, zlib.DEFLATED, -zlib.MAX_WBITS)
    stream = deflated.compress(data) + deflated.flush()
    for label, raw, size, match in [
            ("short", stream[:-8], len(data), "deflate stream ends early"),
            ("trailing", stream + b"junk", len(data), "bytes after its deflate stream"),
            ("undersized", stream, len(data) + 5, f"inflates to {len(data)} bytes, not its "
                                                  f"declared {len(data) + 5}")]:
        entries = [(n, zipfile.ZIP_STORED, src.read(n), src.getinfo(n).file_size,
                    src.getinfo(n).CRC) for n in src.namelist() if n != name]
        entries.append((name, zipfile.ZIP_DEFLATED, raw, size, zlib.crc32(data)))
        path = tmp_path / f"{label}.d3"
        path.write_bytes(_outer(_raw_zip(entries), config))
        _assert_refused(path, ArtifactError, match)


@pytest.mark.parametrize("case", ["total", "directory"])
def test_payload_caps(tmp_path, real, monkeypatch, case):
    if case == "total":
        monkeypatch.setattr(torch_payload, "MAX_TORCH_BYTES", 10_000)
        match = "would inflate to more than 10000 bytes"
    else:
        monkeypatch.setattr(torch_payload, "MAX_ZIP_DIRECTORY_BYTES", 100)
        match = r"zip directory declares \d+ bytes \(more than 100\)"
    path = tmp_path / "capped.d3"
    path.write_bytes(_outer(real[1], real[2]))
    _assert_refused(path, ArtifactError, match)


def test_bytearray_bomb_in_state_dict_pickle(tmp_path):
    """torch's own weights_only list admits builtins.bytearray; ours does not."""
    path = tmp_path / "bytearray.d3"
    path.write_bytes(_outer(_torch_zip({"policy": _Bytearray()}, b"")))
    _assert_refused(path, UnsafePickleError, r"torch payload: (__builtin__|builtins)\.bytearray",
                    max_peak=1 << 20)


@pytest.mark.parametrize("state, record, match", [
    ({"w": _Tensor(_Ref(10 ** 9), (10 ** 9,), (1,))}, bytes(16),
     r"storage '0' \(1000000000 x FloatStorage\) needs 4000000000 bytes; its record has 16"),
    ({"w": _Tensor(_Ref(4), (1000,), (1,))}, bytes(16), r"needs 1000 elements of storage '0'"),
    ({"w": _Tensor(_Ref(4), (2, 2), (2, 1), offset=3)}, bytes(16), "needs 7 elements"),
    ({"w": _Tensor(_Ref(4), (4,), (-1,))}, bytes(16), "malformed tensor"),
    ({"w": _Tensor("not a storage", (4,), (1,))}, bytes(16), "malformed tensor"),
])
def test_tensors_must_fit_their_storage_and_records(tmp_path, state, record, match):
    path = tmp_path / "tensor.d3"
    path.write_bytes(_outer(_torch_zip(state, record)))
    _assert_refused(path, ArtifactError, match, max_peak=4 << 20)


def test_malformed_zips(tmp_path, real):
    payload = real[1]
    cases = {
        "bzip2": (_rezip(payload, method=zipfile.ZIP_BZIP2), "compression method 12"),
        "dupe": (_zip([("archive/data.pkl", b"x"), ("archive/data.pkl", b"y")]), "duplicate"),
        "no data.pkl": (_zip({"archive/x": b""}), "exactly one <root>/data.pkl"),
        "crc": (payload.replace(b"little", b"LITTLE", 1), "fails its CRC-32 check"),
        "truncated": (payload[: len(payload) // 2], "not a zip archive"),
    }
    for name, (data, match) in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.d3"
        path.write_bytes(_outer(data, real[2]))
        _assert_refused(path, ArtifactError, match)


def test_config_asking_for_bigger_networks_allocates_nothing(tmp_path, real):
    _, payload, config = real
    for i, change in enumerate([
            lambda c: c["config"]["params"].__setitem__(
                "encoder_factory", {"type": "vector", "params": {"hidden_units": [4096, 4096]}}),
            lambda c: c.__setitem__("observation_shape", [100_000])]):
        doc = json.loads(config)
        change(doc)
        path = tmp_path / f"big{i}.d3"
        path.write_bytes(_outer(payload, json.dumps(doc)))
        _assert_refused(path, ArtifactError, "the config and the checkpoint disagree")
    for i, text in enumerate(["not json", "[1, 2]", '{"config": 1}']):
        path = tmp_path / f"cfg{i}.d3"
        path.write_bytes(_outer(payload, text))
        _assert_refused(path, ArtifactError, "config")


def test_real_files_still_load(real):
    checkpoint, config, version = read_d3(real[0])
    assert version == "2.8.1" and config["config"]["type"] == "bc" and set(checkpoint) == {"imitator", "optim"}


# ---------------------------------------------------------------- the release

def _release(tmp_path, trained, rows, table="BC", extra_tables=()):
    files = tmp_path / "files"
    files.mkdir()
    trained[("bc", CONTINUOUS)].algo.save(str(files / "bc.d3"))
    (files / "build.d3").write_bytes(b"\x80\x02}X\x01\x00\x00\x00aK\x01sb.")
    db = tmp_path / "all_results.db"
    con = sqlite3.connect(db)
    con.execute(f"CREATE TABLE {quote_identifier(table)} (environment TEXT, score REAL, "
                "file_path TEXT, learning_rate, policy_type TEXT, note)")
    con.executemany(f"INSERT INTO {quote_identifier(table)} VALUES (?, ?, ?, ?, ?, ?)", rows)
    for sql in extra_tables:
        con.execute(sql)
    con.commit()
    con.close()
    return db, files


GOOD_ROW = (GOOD, 0.5, "bc.d3", 1e-3, "deterministic", "seed 0")


@pytest.mark.parametrize("bad, match", [
    ((GOOD, 0.4, "bc.d3", "oops", "deterministic", None), "hyperparameter 'learning_rate' = 'oops'"),
    ((GOOD, 0.4, "bc.d3", 5.0, "deterministic", None), "outside the study's range"),
    ((GOOD, 0.4, "bc.d3", 1e-3, "greedy", None), "hyperparameter 'policy_type'"),
    ((GOOD, 0.4, "bc.d3", 1e-3, "deterministic", b"\x00blob"), "holds a bytes"),
    ((GOOD, float("nan"), "bc.d3", 1e-3, "deterministic", None), "not a finite number"),
    ((GOOD, 0.4, "build.d3", 1e-3, "deterministic", None), "opcode BUILD"),
])
def test_bad_rows_are_skipped_or_named(trained, tmp_path, bad, match):
    db, files = _release(tmp_path, trained, [GOOD_ROW, bad, GOOD_ROW])
    zoo = tmp_path / "zoo"
    before = tree_snapshot(files), db.read_bytes()
    exc_type = UnsafePickleError if "BUILD" in match else ReleaseImportError
    # the BUILD row is found while converting, after row 1 was converted: the zoo and the release
    # stay unchanged but the home gains the references cache (counted apart in BENCHMARKS.md)
    guard = leaves_unchanged(tmp_path) if exc_type is ReleaseImportError else contextlib.nullcontext()
    with guard, pytest.raises(exc_type, match=match) as ei:
        import_release(db, files, zoo)
    if exc_type is ReleaseImportError:
        assert str(ei.value).startswith("table BC, rowid 2:")
    assert not zoo.exists()
    assert (tree_snapshot(files), db.read_bytes()) == before
    report = import_release(db, files, zoo, skip_bad=True)
    assert report.imported == [f"bc/{GOOD}/trial-0", f"bc/{GOOD}/trial-2"]
    assert [(t, r) for t, r, _ in report.skipped] == [("BC", 2)]
    assert re.search(match, report.skipped[0][2])
    assert (tree_snapshot(files), db.read_bytes()) == before


def test_hyperparameters_are_validated_and_cleaned(trained, tmp_path):
    import jumpstart_zoo as jz

    db, files = _release(tmp_path, trained, [(GOOD, 0.5, "bc.d3", 2e-3, "stochastic", "n")])
    zoo = tmp_path / "zoo"
    import_release(db, files, zoo)
    card = jz.info(f"bc/{GOOD}/trial-0", zoo=zoo)
    assert card.config["hyperparameters"] == {"learning_rate": 0.002, "policy_type": "stochastic",
                                              "note": "n"}  # unknown columns kept as they are
    assert card.row["hp.bc.learning_rate"] == 0.002

@pytest.mark.parametrize("table", ['B"C', 'B""C"', 'B" --C'])
def test_table_names_with_quotes_are_read_safely(trained, tmp_path, table):
    db, files = _release(tmp_path, trained, [GOOD_ROW], table=table,
                         extra_tables=['CREATE TABLE "x""; --" (k TEXT)'])
    report = import_release(db, files, tmp_path / "zoo")
    assert report.imported == [f"bc/{GOOD}/trial-0"]
    assert report.ignored_tables == ['x"; --']


def test_two_tables_of_one_algorithm_are_refused(trained, tmp_path):
    db, files = _release(tmp_path, trained, [GOOD_ROW], table='B"C', extra_tables=[
        "CREATE TABLE BC (environment TEXT, score REAL, file_path TEXT)"])
    with leaves_unchanged(tmp_path), pytest.raises(ReleaseImportError, match="both hold algorithm bc"):
        import_release(db, files, tmp_path / "zoo")
    assert not (tmp_path / "zoo").exists()


def test_corrupt_database(tmp_path):
    db = tmp_path / "x.db"
    con = sqlite3.connect(db)
    con.execute("CREATE TABLE BC (environment TEXT, score REAL, file_path TEXT)")
    con.executemany("INSERT INTO BC VALUES (?, ?, ?)", [("e" * 500, 0.1, "f")] * 200)
    con.commit()
    con.close()
    data = bytearray(db.read_bytes())
    data[4096:] = b"\xff" * (len(data) - 4096)  # header and schema page intact, the rest garbage
    db.write_bytes(bytes(data))
    with leaves_unchanged(tmp_path), pytest.raises(ReleaseImportError, match="BC|not an SQLite"):
        import_release(db, tmp_path, tmp_path / "zoo")
    assert not (tmp_path / "zoo").exists()


@pytest.mark.parametrize("bad, skip, code, match", [
    ("build.d3", False, 2, "opcode BUILD"),
    ("bc.d3", False, 2, "table BC, rowid 2: hyperparameter 'learning_rate' = 'oops'"),
    ("build.d3", True, 0, None),
])
def test_cli_one_line_no_traceback(trained, tmp_path, bad, skip, code, match):
    lr = "oops" if bad == "bc.d3" else 1e-3
    db, files = _release(tmp_path, trained, [GOOD_ROW, (GOOD, 0.1, bad, lr, "deterministic", None)])
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    before = tree_snapshot(files), db.read_bytes()
    cmd = [EXE, "import-jumpstart", "--db", str(db), "--files", str(files),
           "--zoo", str(tmp_path / "zoo"), *(["--skip-bad", "--json"] if skip else [])]
    # --skip-bad imports the good row (not a refusal); the BUILD row is found after row 1 was
    # converted, which wrote the references cache in the home: neither is counted as clean
    refusal = leaves_unchanged(tmp_path) if bad == "bc.d3" else contextlib.nullcontext()
    with refusal:
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd, timeout=600,
                           env={**os.environ, "JUMPSTART_ZOO_HOME": str(tmp_path / "home")})
    assert r.returncode == code, r.stderr
    assert "Traceback" not in r.stderr + r.stdout
    if match:
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and match in lines[0], r.stderr
        assert not (tmp_path / "zoo").exists()
    else:
        assert f"bc/{GOOD}/trial-0" in r.stdout and "build.d3" in r.stdout
    assert (tree_snapshot(files), db.read_bytes()) == before
    assert tree_snapshot(cwd) == {}
