"""Bad input never ends in a traceback: every CLI command x every file it reads x every way
that file can be bad exits with status 2 and ONE stderr line naming the file.

The table below is the contract. A row is a command line, the file it reads that is spoiled
(a path inside the good fixtures built once per module) and the exit status expected for
every kind of damage:

    kind        what is done to the file
    missing     deleted
    empty       truncated to 0 bytes
    truncated   its first half kept
    garbage     replaced by 256 bytes that are neither UTF-8 nor any format read here
    flipped     one byte in the middle inverted (same size: only a checksum tells)
    json        replaced by valid JSON of the wrong shape (`[1, 2, 3]`, or a JSON object
                where a binary file is expected)
    directory   replaced by an empty directory
    unreadable  chmod 000; when the tests run as root (who reads it anyway) the command runs
                with the effective uid of the user `nobody` on world-readable copies of the
                other fixtures (skipped if there is no such user)

Directories (a scenario directory) have their own kinds: missing, empty (no files) and
garbage (a file where the directory should be). Config override rows spoil a key instead of
a file (`typo`): the key must be named.

Exit 2 everywhere except `motionlm data verify` on a shard or the index: a bad data file is
its finding (exit 1, the file named on its own line), only a bad meta/info.json is bad input;
and `motionlm data convert` on a source file whose records do not decode: the data is bad,
not the command (exit 1, one error line naming the file).

Each case runs `motionlm.cli.main(argv)` in-process; an exception escaping main() fails the
test with its traceback, as it would reach a user.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from motionlm.cli import main

KINDS = ("missing", "empty", "truncated", "garbage", "json", "directory", "unreadable")
DIR_KINDS = ("missing", "empty", "garbage")
ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


def _nobody() -> tuple[int, int] | None:
    """(uid, gid) of the unprivileged user, if there is one."""
    try:
        import pwd

        u = pwd.getpwnam("nobody")
    except (ImportError, KeyError):
        return None
    return u.pw_uid, u.pw_gid


NOBODY = _nobody()

# Tiny model and data settings so a fixture run trains in seconds (tests/test_train_loop.py).
TINY = (
    "model.d_model=32 model.num_heads=2 model.enc_layers=1 model.dec_layers=1 "
    "model.num_latents=8 features.num_context=6 features.num_polylines=4 num_workers=0 "
    "progress=false num_threads=1 val_windows=4 val_rollout_windows=1 val_rollouts=2 "
    "max_steps=1 batch_size=2 warmup_steps=0 eval_every=0 val_fraction=0"
).split()
FT = ["num_workers=0", "progress=false", "num_threads=1", "max_steps=1", "batch_size=2"]

# Fixture files (paths inside the fixture root; the first part is the fixture copied per case).
INFO = "ds/meta/info.json"
INDEX = "ds/meta/index.safetensors"
SHARD = "ds/shards/000000.safetensors"
DATASET = (INFO, INDEX, SHARD)
PRE = "run/checkpoints/000001/pretrained_model"
CHECKPOINT = (
    f"{PRE}/model.safetensors",
    f"{PRE}/tokenizer.safetensors",
    f"{PRE}/config.json",
    "run/checkpoints/last",
)
STATE = "run/checkpoints/000001/training_state/state.pt"
EXPORT = (
    "exp/export.json",
    "exp/encoder.onnx",
    "exp/decoder_step.onnx",
    "exp/tokenizer/delta_centres.npy",
)


@dataclass(frozen=True)
class Row:
    command: str  # argv; {name} is a fixture path, {out} a fresh output directory
    file: str  # the spoiled file / directory, or the misspelt key of a `typo` row
    exit: int = 2
    kinds: tuple[str, ...] = KINDS


PRETRAIN = "pretrain --data {ds} --out {out} " + " ".join(TINY)
DAGGER = "dagger --init {run} --data {ds} --out {out} --rounds 1 --episodes 1"
EVAL_CKPT = "eval --model {run} --episodes 1 --out {out}"
PROBE = "probe brake --model {run} --data {ds} --scenes all --rollouts 2"
CONVERT = "data convert --format womd {womd.tfrecord} --out {out}"
DG_PROBE = "dagger-probe {dg_probe} --data {ds} --out {out} --model init --max-windows 2"

TABLE: list[Row] = [
    # --- dataset files
    *(Row("data info {ds}", f) for f in DATASET),
    Row("data verify {ds}", INFO),
    Row("data verify {ds}", INDEX, exit=1),
    Row("data verify {ds}", SHARD, exit=1),
    Row("data verify --json {ds}", SHARD, exit=1),
    *(Row("tokenizer stats --data {ds} --max-windows 50", f) for f in DATASET),
    Row("tokenizer stats --data {ds} --vocab {vocab.safetensors}", "vocab.safetensors"),
    *(Row(PRETRAIN, f) for f in DATASET),
    *(Row(DAGGER, f) for f in DATASET),
    *(Row("eval --model {run} --open-loop --data {ds} --out {out}", f) for f in DATASET),
    *(Row("viz --data {ds} --scene 0 --rrd {out}/scene.rrd", f) for f in DATASET),
    *(Row(PROBE, f) for f in DATASET),
    *(Row(DG_PROBE, f) for f in DATASET),
    # --- checkpoint files (model dir) and training state (--resume)
    *(Row("finetune --init {run} --data {ds} --out {out} " + " ".join(FT), f) for f in CHECKPOINT),
    *(Row(DAGGER, f) for f in CHECKPOINT),
    *(Row(EVAL_CKPT, f) for f in CHECKPOINT),
    *(Row("export --model {run} --out {out}", f) for f in CHECKPOINT),
    *(Row(PROBE, f) for f in CHECKPOINT),
    Row("pretrain --data {ds} --out {run} --resume " + " ".join(TINY), STATE),
    Row("pretrain --data {ds} --out {run} --resume " + " ".join(TINY), "run/config.json"),
    Row("finetune --init {run} --data {ds} --out {run} --resume " + " ".join(FT), STATE),
    # --- an export directory
    *(Row("eval --model {exp} --episodes 1 --out {out}", f) for f in EXPORT),
    # --- a scenario directory and a scenario file in it
    Row("eval --model expert --scenarios {scen} --out {out}", "scen", kinds=DIR_KINDS),
    Row(
        "eval --model expert --scenarios {scen} --out {out}",
        "scen/r000-s1-t0005-ttc.json",
        kinds=tuple(k for k in KINDS if k != "missing"),  # a missing file is no scenario
    ),
    # --- config files and a DAgger run's own files (a rerun reads them)
    Row(PRETRAIN + " --config {train.json}", "train.json"),
    Row(DAGGER + " --config {dagger.json}", "dagger.json"),
    Row(  # no config.json is a fresh run, not bad input
        DAGGER.replace("{out}", "{dg_cfg}"),
        "dg_cfg/config.json",
        kinds=tuple(k for k in KINDS if k != "missing"),
    ),
    Row(
        DAGGER.replace("{out}", "{dg_rows}"),
        "dg_rows/rounds.json",
        kinds=tuple(k for k in KINDS if k != "missing"),
    ),
    Row(  # no DONE file (or a directory) is an unfinished round, which is rerun
        DAGGER.replace("{out}", "{dg_done}"),
        "dg_done/rounds/000/DONE",
        kinds=("empty", "truncated", "garbage", "json", "unreadable"),
    ),
    Row(DG_PROBE, "dg_probe/rounds/000/labels.safetensors"),
    # --- misspelt keys
    Row(PRETRAIN + " lrr=0.001", "lrr", kinds=("typo",)),
    Row("finetune --init {run} --data {ds} --out {out} max_stepz=2", "max_stepz", kinds=("typo",)),
    Row(DAGGER + " roundz=2", "roundz", kinds=("typo",)),
    Row(
        "eval --model expert --episodes 1 --out {out} --env-config lanes_cont=3",
        "lanes_cont",
        kinds=("typo",),
    ),
    Row("collect --scenes 1 --out {out} --env-config lanes_cont=3", "lanes_cont", kinds=("typo",)),
    # --- data convert: its arguments, its sources, its output directory
    Row(CONVERT.replace("womd", "waymo", 1), "waymo", kinds=("typo",)),  # unknown --format
    Row(CONVERT, "womd.tfrecord", kinds=("missing", "empty", "directory")),  # no such SRC
    Row(  # a folder without records (a file in its place is a source file: exit 1 above)
        CONVERT.replace("{womd.tfrecord}", "{womd_dir}"), "womd_dir", kinds=("missing", "empty")
    ),
    Row(CONVERT + " --workers 0", "--workers", kinds=("typo",)),
    Row(CONVERT + " --limit -1", "--limit", kinds=("typo",)),
    Row(CONVERT.replace("{out}", "{ds}"), "ds/meta/info.json", kinds=("typo",)),  # not converted
    Row(CONVERT, "womd.tfrecord", exit=1, kinds=("truncated", "garbage", "flipped")),
]

_FLAGS = ("--open-loop", "--scenarios", "--resume", "--config", "--vocab", "--json")


def _label(row: Row) -> str:
    """`data verify --json`, `eval --scenarios`, ...: the command and the flags that tell
    rows apart (the file is in the id too)."""
    words = row.command.split()
    sub = words[1:2] if words[0] in ("data", "tokenizer", "probe") else []
    return " ".join([words[0], *sub, *(w for w in words if w in _FLAGS)])


def _real_sources(root: Path) -> None:
    """The WOMD fixture as `data convert` rows read it: a file, and a folder holding it."""
    from tests.realdata_paths import WOMD_FILE

    if not (root / "womd.tfrecord").exists():
        shutil.copy(WOMD_FILE, root / "womd.tfrecord")
        (root / "womd.tfrecord").chmod(0o644)
        (root / "womd_dir").mkdir()
        shutil.copy(root / "womd.tfrecord", root / "womd_dir" / "part-00000.tfrecord")


CASES = [
    pytest.param(row, kind, id=f"{_label(row)}|{row.file}|{kind}")
    for row in TABLE
    for kind in row.kinds
]


# ----------------------------------------------------------------------------- fixtures


def _scenario_file(d: Path) -> None:
    from motionlm.scenario import make_scenario, write_scenario

    sc = make_scenario(
        round_index=0,
        env="highway-v0",
        env_overrides={},
        seed=1,
        actions=np.zeros((10, 2)),
        event_step=5,
        reason="ttc",
        lead_s=0.2,
        dt=0.1,
        horizon_s=1.0,
    )
    write_scenario(d, sc)


def _export(pre, out: Path) -> None:
    """An ONNX export dir written by `export_model` with placeholder graphs: tracing the real
    model takes ~40 s here, and every bad-export case fails in read_spec before a graph runs.
    The placeholders have the graphs' input and output names, so onnxruntime loads them."""
    import onnx
    from onnx import TensorProto, helper

    import motionlm.export as ex
    import motionlm.export.exporter as exporter

    def placeholder(ep, ins, outs, path):
        nodes = [
            helper.make_node("Constant", [], [o], value=helper.make_tensor(o, 1, [1], [0.0]))
            for o in outs
        ]
        graph = helper.make_graph(
            nodes,
            path.stem,
            [helper.make_tensor_value_info(i, TensorProto.FLOAT, None) for i in ins],
            [helper.make_tensor_value_info(o, TensorProto.FLOAT, None) for o in outs],
        )
        onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), path)

    mp = pytest.MonkeyPatch()
    mp.setattr(exporter, "_onnx_from_program", placeholder)
    try:
        ex.export_model(pre, out, "onnx", check=False, traced=ex.TracedGraphs(None, None))
    finally:
        mp.undo()


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    """Good versions of every file the table spoils, built once."""
    from motionlm.checkpoint import load_pretrained
    from motionlm.config import save_json, to_dict
    from motionlm.dataset import write_dataset
    from motionlm.tokenizer import VerletTokenizer, save_tokenizer
    from motionlm.train.dagger import DaggerConfig
    from tests.fixtures import toy_scenes

    root = tmp_path_factory.mktemp("good")
    write_dataset(root / "ds", toy_scenes(4, num_agents=5, num_steps=120, seed=11), shard_size=2)
    assert main(["pretrain", "--data", str(root / "ds"), "--out", str(root / "run"), *TINY]) == 0
    _export(load_pretrained(root / "run"), root / "exp")
    _scenario_file(root / "scen")
    save_tokenizer(VerletTokenizer(), root / "vocab.safetensors")
    (root / "train.json").write_text(json.dumps({"seed": 0, "lr": 0.001}, indent=1) + "\n")
    (root / "dagger.json").write_text(json.dumps({"rounds": 1, "episodes": 1}, indent=1) + "\n")
    dcfg = DaggerConfig(rounds=1, episodes=1)
    save_json({"init": str(root / "run"), **to_dict(dcfg)}, root / "dg_cfg" / "config.json")
    save_json([{"round": "init", "collision_rate": 0.0}], root / "dg_rows" / "rounds.json")
    save_json({"checkpoint": str(root / "run")}, root / "dg_done" / "rounds" / "000" / "DONE")
    _probe_run(root)
    return root


def _probe_run(root: Path) -> None:
    """root/dg_probe: a finished DAgger round (scenes, one expert label, DONE) to probe."""
    from types import SimpleNamespace

    from motionlm.config import save_json
    from motionlm.dataset import write_dataset
    from motionlm.train.dagger.labels import LABELS_FILE, save_labels
    from motionlm.train.dagger.rollouts import Label
    from tests.fixtures import toy_scenes

    rdir = root / "dg_probe" / "rounds" / "000"
    scenes = toy_scenes(1, num_agents=5, num_steps=120, seed=12)
    write_dataset(rdir, scenes)
    sc, t0, S = scenes[0], 20, 20
    e = sc.ego
    label = Label(
        step=t0,
        xy=sc.tracks.xy[e, t0 + 1 : t0 + 1 + S].astype(np.float64),
        heading=sc.tracks.heading[e, t0 + 1 : t0 + 1 + S].astype(np.float64),
        speed=sc.tracks.speed[e, t0 + 1 : t0 + 1 + S].astype(np.float64),
        reason="dagger",
    )
    assert save_labels(rdir / LABELS_FILE, [SimpleNamespace(seed=1, labels=[label])], 0, S) == 1
    save_json({"init": str(root / "run")}, root / "dg_probe" / "config.json")
    save_json({"checkpoint": str(root / "run")}, rdir / "DONE")


def _spoil(path: Path, kind: str) -> None:
    if kind == "missing":
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    elif path.is_dir():  # directory kinds
        shutil.rmtree(path)
        if kind == "empty":
            path.mkdir()
        elif kind == "garbage":
            path.write_bytes(_GARBAGE)
        else:
            raise AssertionError(kind)
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    elif kind == "garbage":
        path.write_bytes(_GARBAGE)
    elif kind == "json":
        json_file = path.suffix == ".json" or path.name == "DONE"
        path.write_text("[1, 2, 3]\n" if json_file else '{"format": "not this file"}\n')
    elif kind == "directory":
        path.unlink()
        path.mkdir()
    elif kind == "unreadable":
        path.chmod(0)
    elif kind == "flipped":
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(data))
    else:
        raise AssertionError(kind)


# invalid UTF-8 (0xff never occurs in UTF-8), not JSON, not a safetensors / zip / onnx header
_GARBAGE = b"\xff\xfe\x00\x01" + np.random.default_rng(0).bytes(252)


# ----------------------------------------------------------------------------- the test


@contextlib.contextmanager
def _as_nobody() -> Iterator[None]:
    """Run as the unprivileged user: root reads a chmod-000 file, a user gets PermissionError."""
    assert NOBODY is not None
    os.setegid(NOBODY[1])
    os.seteuid(NOBODY[0])
    try:
        yield
    finally:
        os.seteuid(0)
        os.setegid(0)


def _main(argv: list[str], unprivileged: bool = False) -> int:
    """main(argv); an exception escaping it fails the test with its traceback."""
    try:
        with _as_nobody() if unprivileged else contextlib.nullcontext():
            return main(argv)
    except SystemExit as e:  # argparse usage errors are not what this table is about
        pytest.fail(f"SystemExit({e.code}) from {argv}")


@pytest.mark.parametrize(("row", "kind"), CASES)
def test_bad_input_exits_2_naming_the_file(good, tmp_path, capsys, row: Row, kind: str) -> None:
    switch_user = kind == "unreadable" and ROOT
    if switch_user and NOBODY is None:
        pytest.skip("running as root without a 'nobody' user: root reads a chmod-000 file")
    if row.command.startswith("data convert"):
        _real_sources(good)  # only these rows need the real-data fixtures
    work = Path(tempfile.mkdtemp(prefix="motionlm-bad-input-")) if switch_user else tmp_path
    try:
        # Copies of the fixtures the command reads: the spoiled one must be a copy, and an
        # unprivileged user must be able to read the others and write {out}.
        places = {"out": work / "out"}
        for name in set(re.findall(r"\{([^}]+)\}", row.command)) - {"out"}:
            copy = shutil.copytree if (good / name).is_dir() else shutil.copy
            copy(good / name, work / name)
            places[name] = work / name
        argv = row.command.split()
        for k, v in places.items():
            argv = [a.replace("{" + k + "}", str(v)) for a in argv]
        target = work / row.file
        if switch_user:
            # As root first, with the file empty: imports the modules this command needs from
            # paths the unprivileged user may not read (the interpreter's own library).
            good_bytes = target.read_bytes()
            _spoil(target, "empty")
            _main(argv)
            target.write_bytes(good_bytes)
            capsys.readouterr()
            shutil.rmtree(places["out"], ignore_errors=True)
            for p in [work, *work.rglob("*")]:  # also what that run wrote
                p.chmod(0o777 if p.is_dir() else 0o666)
        if kind != "typo":
            _spoil(target, kind)
        rc = _main(argv, unprivileged=switch_user)
    finally:
        if switch_user:
            shutil.rmtree(work, ignore_errors=True)
    cap = capsys.readouterr()
    out, err = cap.out, cap.err
    assert "Traceback" not in err, err
    lines = [x for x in err.splitlines() if x.startswith("motionlm ") and ": error: " in x]
    name = Path(row.file).name
    if row.exit == 2:
        assert rc == 2, f"exit {rc}, stderr:\n{err}"
        assert len(lines) == 1, f"want one error line, stderr:\n{err}"
        assert name in lines[0], f"{name!r} not named:\n{err}"
    elif argv[:2] == ["data", "convert"]:  # a bad record: one error line naming its file
        assert rc == row.exit, f"exit {rc}, stderr:\n{err}"
        assert len(lines) == 1, f"want one error line, stderr:\n{err}"
        assert name in lines[0], f"{name!r} not named:\n{err}"
    else:  # data verify: the bad file on its own line of the report, the rest intact
        assert rc == row.exit, f"exit {rc}, stderr:\n{err}"
        if "--json" in argv:
            report = json.loads(out)
            bad = [f["file"] for f in report["files"] if not f["ok"]]
            assert bad == [row.file.split("/", 1)[1]], report
            assert (report["intact"], report["total"]) == (2, 3), report
        else:
            assert any(name in line for line in out.splitlines()), out
            assert "2 of 3 files intact" in out, out


def test_the_good_fixtures_are_accepted(good, capsys) -> None:
    """Each file the table spoils is read without error as built, so the damage is what the
    table's commands answer."""
    from motionlm.checkpoint import load_pretrained, load_training_state
    from motionlm.runtime import load_exported
    from motionlm.scenario import load_scenarios
    from motionlm.tokenizer import load_tokenizer

    assert main(["data", "verify", str(good / "ds")]) == 0
    assert "3 of 3 files intact" in capsys.readouterr().out
    assert main(["data", "info", str(good / "ds")]) == 0
    load_pretrained(good / "run")
    assert load_training_state(good / "run")["step"] == 1
    assert load_exported(good / "exp").spec.decoding.vocab_size > 0
    assert len(load_scenarios(good / "scen")) == 1
    load_tokenizer(good / "vocab.safetensors")
    for name in ("train.json", "dagger.json", "dg_cfg/config.json", "dg_rows/rounds.json"):
        json.loads((good / name).read_text())


def test_the_convert_fixtures_are_accepted(good, tmp_path, capsys) -> None:
    """The WOMD file and folder the `data convert` rows spoil convert as they are."""
    _real_sources(good)
    for src in ("womd.tfrecord", "womd_dir"):
        argv = ["data", "convert", "--format", "womd", str(good / src), "--out"]
        assert main([*argv, str(tmp_path / src)]) == 0
        assert "wrote 1 scenes of 1 womd records" in capsys.readouterr().out


def test_every_command_is_in_the_table():
    """A new command gets rows here. `demo` reads no input file: it makes its own data."""
    from motionlm.cli import COMMANDS

    assert set(COMMANDS) - {"demo"} <= {row.command.split()[0] for row in TABLE}
