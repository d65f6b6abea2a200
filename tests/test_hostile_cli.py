"""Table-driven: hostile inputs through the real CLIs' entry points.

Each case runs the console script's own ``main()`` (``jumpstart_zoo.cli:main`` or
``eval_harness.cli:main``, what ``[project.scripts]`` installs) in this process with its argv,
cwd, environment and stderr; the cases in :data:`IN_A_SUBPROCESS` (one per script, the held lock
and the decompression bomb) run the installed executables in a fresh subprocess instead, as a
user types them. A subprocess costs ~10 s of imports a case on this machine; in-process the table
runs in a fraction of that with the same checks.

For every case: exit code 2, exactly one line on stderr, no traceback, and the zoo, the home
folder and the working directory are byte-for-byte what they were. The cases are usage
mistakes, crafted run directories, crafted manifests and artifact files, crafted dataset
metadata, crafted MCAP logs, protocols, score tables and release files. The count is reported
in BENCHMARKS.md ("hostile inputs tried / refused cleanly").
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import CLEAN_REFUSALS, CONTINUOUS, DISCRETE, artifact_folder, tree_snapshot
from manifest_forge import forge, to_legacy, zoo_rows

import jumpstart_zoo as jz

BIN = Path(sys.executable).parent
PID = f"iql/{CONTINUOUS}/seed-0"
PENDULUM_META = "jumpstart-demo/invertedpendulum/expert-v0/data/metadata.json"


@dataclass
class Ctx:
    """What a case may craft in: a fresh zoo copy, a scratch folder, the run dirs, the datasets."""

    zoo: Path
    scratch: Path
    runs: dict
    minari: Path


@dataclass
class Case:
    name: str
    exe: str
    make: Callable[[Ctx], list[str]]
    env: dict | None = None


# -- crafting helpers ------------------------------------------------------------------------

def _run_copy(ctx: Ctx, edit: Callable[[Path], None], key=("iql", CONTINUOUS)) -> Path:
    dest = ctx.scratch / "run"
    shutil.copytree(ctx.runs[key], dest)
    edit(dest)
    return dest


def _json_edit(name: str, fn):
    def edit(d: Path):
        doc = json.loads((d / name).read_text())
        fn(doc)
        (d / name).write_text(json.dumps(doc))
    return edit


def _header(header_bytes: bytes):
    def edit(d: Path):
        (d / "model.safetensors").write_bytes(len(header_bytes).to_bytes(8, "little") + header_bytes)
    return edit


def _manifest_column(ctx: Ctx, column: str, fn) -> None:
    table = zoo_rows(ctx.zoo)
    field = table.schema.field(column)
    i = table.column("policy_id").to_pylist().index(PID)
    values = table.column(column).to_pylist()
    values = fn(values, i)
    table = table.set_column(table.column_names.index(column), field, pa.array(values, field.type))
    forge(ctx.zoo, table)


def _set(value):
    def fn(values, i):
        values[i] = value
        return values
    return fn


def _model(ctx: Ctx) -> Path:
    return artifact_folder(ctx.zoo, PID) / "model.safetensors"


def _info(ctx: Ctx) -> list[str]:
    return ["info", PID, "--zoo", str(ctx.zoo)]


def _then_info(craft):
    def make(ctx: Ctx) -> list[str]:
        craft(ctx)
        return _info(ctx)
    return make


def _then_run(craft):
    """Craft, then evaluate: the one command that reads the weights."""
    def make(ctx: Ctx) -> list[str]:
        craft(ctx)
        return ["run", PID, "--zoo", str(ctx.zoo), "--episodes", "1"]
    return make


def _schema_version_one(ctx: Ctx) -> None:
    path = to_legacy(ctx.zoo)  # the one-file manifest (and hf:// snapshot) reader
    table = pq.read_table(path)
    meta = dict(table.schema.metadata)
    meta[b"jumpstart_zoo.schema_version"] = b"one"
    pq.write_table(table.replace_schema_metadata(meta), path)


def _truncate_manifest(ctx: Ctx) -> None:
    path = to_legacy(ctx.zoo)  # the one-file manifest (and hf:// snapshot) reader
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _manifest_symlink(ctx: Ctx) -> None:
    path = to_legacy(ctx.zoo)  # the one-file manifest (and hf:// snapshot) reader
    path.unlink()
    path.symlink_to("/dev/zero")


def _duplicate_ids(ctx: Ctx) -> None:
    table = zoo_rows(ctx.zoo)
    forge(ctx.zoo, pa.concat_tables([table, table]))


def _dev_zero_model(ctx: Ctx) -> None:
    _model(ctx).unlink()
    _model(ctx).symlink_to("/dev/zero")


def _grow_model(ctx: Ctx) -> None:
    with open(_model(ctx), "ab") as f:
        f.write(b"\0" * 100)


def _flip_config(ctx: Ctx) -> None:
    path = artifact_folder(ctx.zoo, PID) / "config.json"
    data = bytearray(path.read_bytes())
    data[20] ^= 1
    path.write_bytes(bytes(data))


def _evaluations_garbage(ctx: Ctx) -> list[str]:
    (ctx.zoo / "manifests" / "evaluations.parquet").write_bytes(b"PAR1 not really parquet")
    return ["list", "--zoo", str(ctx.zoo), "--protocol", "x"]


def _dataset_meta(ctx: Ctx, edit) -> None:
    path = ctx.minari / PENDULUM_META
    meta = json.loads(path.read_text())
    spec = json.loads(meta["env_spec"])
    edit(spec)
    meta["env_spec"] = json.dumps(spec)
    path.write_text(json.dumps(meta))


def _eval_with_spec(edit):
    def make(ctx: Ctx) -> list[str]:
        _dataset_meta(ctx, edit)
        return ["run", f"bc/{CONTINUOUS}/seed-0", "--zoo", str(ctx.zoo), "--episodes", "1"]
    return make


def _mcap_like(ctx: Ctx) -> list[str]:
    path = ctx.scratch / "fake.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + os.urandom(64))
    return ["audit", str(path)]


def _not_mcap(ctx: Ctx) -> list[str]:
    path = ctx.scratch / "x.mcap"
    path.write_text("hello")
    return ["audit", str(path)]


def _protocol_file(doc):
    def make(ctx: Ctx) -> list[str]:
        path = ctx.scratch / "p.json"
        path.write_text(json.dumps(doc) if not isinstance(doc, str) else doc)
        return ["run", f"bc/{CONTINUOUS}/seed-0", "--zoo", str(ctx.zoo), "--protocol", str(path)]
    return make


def _scores(text: str):
    def make(ctx: Ctx) -> list[str]:
        path = ctx.scratch / "scores.csv"
        path.write_text(text)
        return ["analyze", "leaderboard", "--scores", str(path)]
    return make


def _release(sql: list[str], d3: bytes | None = None):
    def make(ctx: Ctx) -> list[str]:
        files = ctx.scratch / "files"
        files.mkdir()
        if d3 is not None:
            (files / "a.d3").write_bytes(d3)
        db = ctx.scratch / "all_results.db"
        con = sqlite3.connect(db)
        for statement in sql:
            con.execute(statement)
        con.commit()
        con.close()
        return ["import-jumpstart", "--db", str(db), "--files", str(files), "--zoo",
                str(ctx.scratch / "newzoo")]
    return make


def _lock_held(ctx: Ctx) -> list[str]:
    return ["publish", str(ctx.runs[("cql", CONTINUOUS)]), "--zoo", str(ctx.zoo)]


_REDUCE_BOMB = b"\x80\x04cbuiltins\nbytearray\nJ\x00\xca\x9a;\x85R."  # bytearray(10**9)
_TABLE = "CREATE TABLE IQL (environment TEXT, score REAL, file_path TEXT, expectile REAL)"

CASES = [
    # usage mistakes
    Case("unknown flag", "jumpstart-zoo", lambda c: ["list", "--no-such-flag"]),
    Case("missing argument", "jumpstart-zoo", lambda c: ["info"]),
    Case("non-numeric score bound", "jumpstart-zoo", lambda c: ["list", "--min-score", "abc"]),
    Case("unknown command", "jumpstart-zoo", lambda c: ["nosuchcommand"]),
    Case("top 0", "jumpstart-zoo", lambda c: ["list", "--zoo", str(c.zoo), "--top", "0"]),
    Case("sort by a list column", "jumpstart-zoo", lambda c: ["list", "--zoo", str(c.zoo), "--sort", "aliases"]),
    Case("unknown sort key", "jumpstart-zoo", lambda c: ["list", "--zoo", str(c.zoo), "--sort", "nope"]),
    Case("misspelt dataset", "jumpstart-zoo", lambda c: ["info", "iql/antmaze-larg-play/trial-1", "--zoo", str(c.zoo)]),
    Case("unicode id", "jumpstart-zoo", lambda c: ["info", "iql/démo-ünïcode/trial-1", "--zoo", str(c.zoo)]),
    Case("leading-zero trial", "jumpstart-zoo", lambda c: ["info", f"iql/{CONTINUOUS}/trial-01", "--zoo", str(c.zoo)]),
    Case("revision on a local zoo", "jumpstart-zoo", lambda c: ["info", f"{PID}@v1", "--zoo", str(c.zoo)]),
    Case("zoo is a file", "jumpstart-zoo", lambda c: ["list", "--zoo", str(c.zoo / "manifests" / "policies.delta" / "_delta_log" / "00000000000000000000.json")]),
    Case("malformed hf zoo", "jumpstart-zoo", lambda c: ["list", "--zoo", "hf://only-one-part"]),
    Case("eval unknown flag", "jumpstart-eval", lambda c: ["run", "--bogus"]),
    Case("eval zero episodes", "jumpstart-eval", lambda c: ["run", PID, "--zoo", str(c.zoo), "--episodes", "0"]),
    Case("eval negative envs", "jumpstart-eval", lambda c: ["run", PID, "--zoo", str(c.zoo), "--num-envs", "-1"]),
    Case("eval unknown protocol name", "jumpstart-eval", lambda c: ["run", PID, "--zoo", str(c.zoo), "--protocol", "no-such-protocol"]),
    Case("record into an hf zoo", "jumpstart-eval", lambda c: ["run", PID, "--zoo", "hf://org/name", "--record"]),
    # crafted run directories (publish)
    Case("run dir missing a file", "jumpstart-zoo", lambda c: ["publish", str(_run_copy(c, lambda d: (d / "config.json").unlink())), "--zoo", str(c.zoo)]),
    Case("config not JSON", "jumpstart-zoo", lambda c: ["publish", str(_run_copy(c, lambda d: (d / "config.json").write_text("{nope"))), "--zoo", str(c.zoo)]),
    Case("config with NaN", "jumpstart-zoo", lambda c: ["publish", str(_run_copy(c, lambda d: (d / "config.json").write_text('{"x": NaN}'))), "--zoo", str(c.zoo)]),
    Case("provenance created_at 5", "jumpstart-zoo", lambda c: ["publish", str(_run_copy(c, _json_edit("provenance.json", lambda p: p.update(created_at=5)))), "--zoo", str(c.zoo)]),
    Case("provenance evaluation [1]", "jumpstart-zoo", lambda c: ["publish", str(_run_copy(c, _json_edit("provenance.json", lambda p: p.update(evaluation=[1])))), "--zoo", str(c.zoo)]),
    Case("provenance libraries 'x'", "jumpstart-zoo", lambda c: ["publish", str(_run_copy(c, _json_edit("provenance.json", lambda p: p.update(libraries="x")))), "--zoo", str(c.zoo)]),
    Case("provenance NaN score", "jumpstart-zoo", lambda c: ["publish", str(_run_copy(c, lambda d: (d / "provenance.json").write_text((d / "provenance.json").read_text().replace('"evaluation": null', '"evaluation": {"normalized_score": NaN}')))), "--zoo", str(c.zoo)]),
    Case("unknown algorithm in config", "jumpstart-zoo", lambda c: ["publish", str(_run_copy(c, _json_edit("config.json", lambda p: p.update(algorithm="os.system")))), "--zoo", str(c.zoo)]),
    Case("pickle renamed model.safetensors", "jumpstart-zoo", lambda c: ["publish", str(_run_copy(c, lambda d: (d / "model.safetensors").write_bytes(_REDUCE_BOMB))), "--zoo", str(c.zoo)]),
    Case("safetensors header []", "jumpstart-zoo", lambda c: ["publish", str(_run_copy(c, _header(b"[]"))), "--zoo", str(c.zoo)]),
    Case("safetensors list __metadata__", "jumpstart-zoo", lambda c: ["publish", str(_run_copy(c, _header(b'{"__metadata__": [1, 2]}'))), "--zoo", str(c.zoo)]),
    Case("safetensors huge header length", "jumpstart-zoo", lambda c: ["publish", str(_run_copy(c, lambda d: (d / "model.safetensors").write_bytes((2**62).to_bytes(8, "little") + b"{}"))), "--zoo", str(c.zoo)]),
    Case("truncated safetensors", "jumpstart-zoo", lambda c: ["publish", str(_run_copy(c, lambda d: (d / "model.safetensors").write_bytes((d / "model.safetensors").read_bytes()[:-7]))), "--zoo", str(c.zoo)]),
    Case("publish over an id", "jumpstart-zoo", lambda c: ["publish", str(c.runs[("iql", CONTINUOUS)]), "--zoo", str(c.zoo)]),
    Case("publish while the lock is held", "jumpstart-zoo", _lock_held, env={"JUMPSTART_ZOO_LOCK_TIMEOUT": "1"}),
    # crafted manifests and artifact files
    Case("schema_version b'one'", "jumpstart-zoo", _then_info(_schema_version_one)),
    Case("truncated manifest", "jumpstart-zoo", _then_info(_truncate_manifest)),
    Case("manifest symlinked to /dev/zero", "jumpstart-zoo", _then_info(_manifest_symlink)),
    Case("artifact_path escapes", "jumpstart-zoo", _then_info(lambda c: _manifest_column(c, "artifact_path", _set("../../outside/pol")))),
    Case("sha256 not hex", "jumpstart-zoo", _then_info(lambda c: _manifest_column(c, "model_sha256", _set("zz")))),
    Case("negative size", "jumpstart-zoo", _then_info(lambda c: _manifest_column(c, "config_size", _set(-1)))),
    Case("unknown status", "jumpstart-zoo", _then_info(lambda c: _manifest_column(c, "status", _set("pwned")))),
    Case("NaN score in the manifest", "jumpstart-zoo", _then_info(lambda c: _manifest_column(c, "normalized_score", _set(float("nan"))))),
    Case("duplicate ids", "jumpstart-zoo", _then_info(_duplicate_ids)),
    Case("model symlinked to /dev/zero", "jumpstart-eval", _then_run(_dev_zero_model)),
    Case("grown model file", "jumpstart-eval", _then_run(_grow_model)),
    Case("flipped config byte", "jumpstart-zoo", _then_info(_flip_config)),
    Case("garbage evaluations table", "jumpstart-zoo", _evaluations_garbage),
    # crafted dataset metadata (the env spec)
    Case("env entry_point os:system", "jumpstart-eval", _eval_with_spec(lambda s: s.update(entry_point="os:system", kwargs={"command": "touch PWNED"}))),
    Case("env wrapper at a module function", "jumpstart-eval", _eval_with_spec(lambda s: s.update(additional_wrappers=[{"name": "W", "entry_point": "os:system", "kwargs": {"command": "touch PWNED"}}]))),
    Case("env unknown kwarg", "jumpstart-eval", _eval_with_spec(lambda s: s.update(kwargs={"xml_file": "/etc/passwd"}))),
    # crafted logs, protocols, score tables, releases
    Case("audit a non-MCAP file", "jumpstart-eval", _not_mcap),
    Case("audit MCAP magic then garbage", "jumpstart-eval", _mcap_like),
    Case("protocol with an unknown field", "jumpstart-eval", _protocol_file({"episodes": 3, "exec": "os.system"})),
    Case("protocol not JSON", "jumpstart-eval", _protocol_file("{episodes: ")),
    Case("scores missing a column", "jumpstart-zoo", _scores("collection,dataset,algorithm\nMuJoCo,hopper-expert,iql\n")),
    Case("scores with a non-numeric score", "jumpstart-zoo", _scores("collection,dataset,algorithm,score\nMuJoCo,hopper-expert,iql,high\n")),
    Case("release is not SQLite", "jumpstart-zoo", lambda c: (c.scratch.joinpath("f").mkdir(), c.scratch.joinpath("db").write_text("nope"),
                                                              ["import-jumpstart", "--db", str(c.scratch / "db"), "--files", str(c.scratch / "f"), "--zoo", str(c.scratch / "z")])[-1]),
    Case("release .d3 REDUCE bomb", "jumpstart-zoo", _release([_TABLE, f"INSERT INTO IQL VALUES ('{CONTINUOUS}', 1.0, 'a.d3', 0.7)"], _REDUCE_BOMB)),
    Case("release file_path escapes", "jumpstart-zoo", _release([_TABLE, f"INSERT INTO IQL VALUES ('{CONTINUOUS}', 1.0, '../../etc/passwd', 0.7)"])),
    Case("release hyperparameter 'oops'", "jumpstart-zoo", _release([_TABLE.replace("expectile REAL", "learning_rate TEXT"), f"INSERT INTO IQL VALUES ('{CONTINUOUS}', 1.0, 'a.d3', 'oops')"], b"")),
    # red-team findings (eval harness)
    Case("dataset ref_min_score 'abc' (with --mcap)", "jumpstart-eval", lambda c: _rt_dataset(c, "ref_min_score", "abc")),
    Case("dataset ref_max_score [1]", "jumpstart-eval", lambda c: _rt_dataset(c, "ref_max_score", [1])),
    Case("dataset requirements [1]", "jumpstart-eval", lambda c: _rt_dataset(c, "requirements", [1])),
    Case("dataset requirements a string", "jumpstart-eval", lambda c: _rt_dataset(c, "requirements", "gymnasium==9")),
    Case("run --mcap under a file", "jumpstart-eval", lambda c: _rt_mcap_under_a_file(c)),
    Case("protocol file not UTF-8", "jumpstart-eval", lambda c: _rt_protocol_bytes(c, b"\xff\xfe\x00garbage")),
    Case("protocol nested 100000 deep", "jumpstart-eval", lambda c: _rt_protocol_bytes(c, b"[" * 100_000 + b"]" * 100_000)),
    Case("protocol name a list", "jumpstart-eval", lambda c: _protocol_file({"schema_version": 1, "episodes": 1, "name": [1, 2]})(c)),
    Case("log decompression bomb", "jumpstart-eval", lambda c: _rt_log(c, data=_rt_bomb)),
    Case("log deep JSON protocol", "jumpstart-eval", lambda c: _rt_log(c, evaluation={"protocol": "[" * 50_000 + "]" * 50_000})),
    Case("log deep JSON message", "jumpstart-eval", lambda c: _rt_log(c, data=lambda t, d: b"[" * 50_000 + b"]" * 50_000 if t == "/episode" else d)),
    Case("log references r_random 'abc'", "jumpstart-eval", lambda c: _rt_log(c, references={"r_random": "abc"})),
    Case("log references r_expert [1]", "jumpstart-eval", lambda c: _rt_log(c, references={"r_expert": [1]})),
    Case("log forged result protocol_id", "jumpstart-eval", lambda c: _rt_log(c, result={"protocol_id": "p-000000000000"})),
    Case("log forged result env_id", "jumpstart-eval", lambda c: _rt_log(c, result={"env_id": "Hopper-v4"})),
    Case("log unknown result key", "jumpstart-eval", lambda c: _rt_log(c, result={"bonus": 1})),
]


#: Cases run as the installed executables in a fresh subprocess (the rest call ``main()``).
IN_A_SUBPROCESS = {"publish while the lock is held", "log decompression bomb"}
MAINS = {"jumpstart-zoo": "jumpstart_zoo.cli:main", "jumpstart-eval": "eval_harness.cli:main"}


def _in_a_subprocess(case: Case) -> bool:
    first = next(c for c in CASES if c.exe == case.exe)
    return case.name in IN_A_SUBPROCESS or case is first


def _call_main(exe: str, argv: list[str], cwd: Path, env: dict, capfd) -> tuple[int, str]:
    """Run ``exe``'s console-script ``main()`` here: ``(exit code, stderr)``.

    Warnings are shown on stderr under Python's default filters, as a fresh interpreter would
    show them (pytest's own capture would otherwise hide a second line).
    """
    import importlib
    import warnings

    module, func = MAINS[exe].split(":")
    main = getattr(importlib.import_module(module), func)
    saved_env, saved_argv, saved_cwd = dict(os.environ), sys.argv, os.getcwd()
    capfd.readouterr()
    try:
        os.environ.clear()
        os.environ.update(env)
        sys.argv = [exe, *argv]
        os.chdir(cwd)
        with warnings.catch_warnings():
            warnings.resetwarnings()
            warnings.simplefilter("default")
            for quiet in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
                warnings.filterwarnings("ignore", category=quiet)
            warnings.showwarning = lambda m, c, f, n, file=None, line=None: sys.stderr.write(
                warnings.formatwarning(m, c, f, n, line))
            try:
                main()
                code = 0
            except SystemExit as exc:
                code = exc.code if isinstance(exc.code, int) else 1
    finally:
        os.chdir(saved_cwd)
        sys.argv = saved_argv
        os.environ.clear()
        os.environ.update(saved_env)
    return code, capfd.readouterr().err


@pytest.fixture(scope="module")
def template(run_dirs, tmp_path_factory):
    z = tmp_path_factory.mktemp("template") / "zoo"
    jz.publish([run_dirs[("iql", CONTINUOUS)], run_dirs[("bc", CONTINUOUS)], run_dirs[("bc", DISCRETE)]], zoo=z)
    return z


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_hostile_input_is_one_line_exit_2_and_changes_nothing(case, template, run_dirs, minari_dir, tmp_path,
                                                             capfd):
    zoo = tmp_path / "zoo"
    shutil.copytree(template, zoo, symlinks=True)
    scratch, cwd, home = tmp_path / "scratch", tmp_path / "cwd", tmp_path / "zoo_home"
    for d in (scratch, cwd, home):
        d.mkdir(exist_ok=True)
    meta = minari_dir / PENDULUM_META
    original_meta = meta.read_bytes()
    lock = None
    try:
        argv = case.make(Ctx(zoo=zoo, scratch=scratch, runs=run_dirs, minari=minari_dir))
        if case.name == "publish while the lock is held":
            from filelock import FileLock

            lock = FileLock(str(zoo / ".zoo.lock"))
            lock.acquire()
        before = (tree_snapshot(zoo), tree_snapshot(home), tree_snapshot(cwd))
        env = {**os.environ, "JUMPSTART_ZOO_HOME": str(home), **(case.env or {})}
        if _in_a_subprocess(case):
            proc = subprocess.run([str(BIN / case.exe), *argv], capture_output=True, text=True,
                                  timeout=300, cwd=cwd, env=env)
            code, stderr = proc.returncode, proc.stderr
        else:
            code, stderr = _call_main(case.exe, argv, cwd, env, capfd)
        after = (tree_snapshot(zoo), tree_snapshot(home), tree_snapshot(cwd))
    finally:
        if lock is not None:
            lock.release()
        meta.write_bytes(original_meta)
    lines = stderr.strip().splitlines()
    assert code == 2, (code, stderr[-2000:])
    assert len(lines) == 1 and "Traceback" not in stderr, stderr[-2000:]
    assert lines[0].startswith("error:"), lines[0]
    assert after == before
    assert not (cwd / "PWNED").exists()
    assert not (scratch / "newzoo").exists() and not (scratch / "z").exists()  # no half-made zoo
    CLEAN_REFUSALS[Path(__file__).name] += 1  # counted for BENCHMARKS.md once every check passed


def test_the_table_is_large_enough():
    assert len(CASES) >= 40 and len({c.name for c in CASES}) == len(CASES)


# -- red-team findings (eval harness): crafting helpers for the cases at the end of CASES ------

_RT_HONEST: dict[str, bytes] = {}


def _rt_dataset(ctx: Ctx, field: str, value) -> list[str]:
    path = ctx.minari / PENDULUM_META
    meta = json.loads(path.read_text())
    meta[field] = value
    path.write_text(json.dumps(meta))
    return ["run", f"bc/{CONTINUOUS}/seed-0", "--zoo", str(ctx.zoo), "--episodes", "1",
            "--mcap", "out.mcap"]  # in the checked cwd: no out.mcap(.incomplete) may be left


def _rt_mcap_under_a_file(ctx: Ctx) -> list[str]:
    (ctx.scratch / "afile").write_text("x")
    return ["run", f"bc/{DISCRETE}/seed-0", "--zoo", str(ctx.zoo), "--episodes", "1",
            "--mcap", str(ctx.scratch / "afile" / "x.mcap")]


def _rt_protocol_bytes(ctx: Ctx, data: bytes) -> list[str]:
    path = ctx.scratch / "p.json"
    path.write_bytes(data)
    return ["run", f"bc/{DISCRETE}/seed-0", "--zoo", str(ctx.zoo), "--protocol", str(path)]


def _rt_bomb(topic: str, data: bytes) -> bytes:
    from eval_harness.mcap_log import MAX_CHUNK_BYTES

    return b" " * (MAX_CHUNK_BYTES + (1 << 20)) + data if topic == "/episode" else data


def _rt_log(ctx: Ctx, *, evaluation=None, references=None, result=None, data=None) -> list[str]:
    """``audit`` of an honest log (made once) rewritten with fields replaced (result values
    JSON-encoded) and ``data(topic, bytes)`` applied to every message."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    if "log" not in _RT_HONEST:
        from eval_harness import Protocol, evaluate

        honest = ctx.scratch / "honest"
        honest.mkdir()
        evaluate(f"bc/{DISCRETE}/seed-0", Protocol(episodes=2, num_envs=1), zoo=ctx.zoo,
                 mcap_path=honest / "log.mcap", references_cache=honest / "refs.json", progress=False)
        _RT_HONEST["log"] = (honest / "log.mcap").read_bytes()
    src, dst = ctx.scratch / "honest.mcap", ctx.scratch / "crafted.mcap"
    src.write_bytes(_RT_HONEST["log"])
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        w = Writer(g)
        w.start()
        for m in reader.iter_metadata():
            record = dict(m.metadata)
            if m.name == "evaluation":
                record.update(evaluation or {})
                if references:
                    record["references"] = json.dumps({**json.loads(record["references"]), **references})
            if m.name == "result":
                record.update({k: json.dumps(v) for k, v in (result or {}).items()})
            w.add_metadata(m.name, record)
        schemas, channels = {}, {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = w.register_channel(channel.topic, channel.message_encoding,
                                                          schemas[schema.id])
            w.add_message(channels[channel.id], log_time=message.log_time, publish_time=message.publish_time,
                          sequence=message.sequence,
                          data=message.data if data is None else data(channel.topic, message.data))
        w.finish()
    return ["audit", str(dst)]
