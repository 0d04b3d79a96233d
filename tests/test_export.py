"""``khepera-lab export``: the C99 and ONNX forms of a policy agree with the numpy actor on 10,000 random
observations (≤ 1e-5 m/s), the C observation reads IR as the lab does, the C compiles with the system
``cc -std=c99 -Wall -Werror``, and a hostile policy folder gets one line and writes nothing outside --out."""

from __future__ import annotations

import ctypes
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import pytest

from khepera_lab.cli.command import main
from khepera_lab.controllers.ddpg import ActorSpec, load_actor_checkpoint, save_actor_checkpoint
from khepera_lab.controllers.features import FEATURE_NAMES
from khepera_lab.deploy.c_source import write_c
from khepera_lab.deploy.onnx_model import INPUT, OUTPUT, write_onnx
from khepera_lab.deploy.policy import ExportError, load_exportable, output_folder
from khepera_lab.sim.sensors import IRResponse

CC = shutil.which("cc")
SAMPLES = 10_000
TOLERANCE = 1e-5


def random_observations(names: tuple[str, ...], rng: np.random.Generator) -> np.ndarray:
    """Observations over and beyond each input's trained range (so that the clipping is exercised)."""
    columns = []
    for name in names:
        if name == "e":
            columns.append(rng.uniform(-np.pi, np.pi, SAMPLES))
        elif name.startswith("ir_"):
            columns.append(rng.uniform(-0.05, 0.4, SAMPLES))
        else:
            columns.append(rng.uniform(-0.5, 4.0, SAMPLES))
    return np.stack(columns, axis=1).astype(np.float32)


def unicycle_policy(tmp_path: Path) -> Path:
    """A (forward, turn) policy with every feature as input and tanh hidden layers."""
    rng = np.random.default_rng(3)
    names = FEATURE_NAMES
    spec = ActorSpec(
        names,
        tuple(-np.pi if n == "e" else 0.0 for n in names),
        tuple(np.pi if n == "e" else 0.7 for n in names),
        tuple(np.pi if n == "e" else 0.7 for n in names),
        (32, 16),
        0.1,
        activation="tanh",
        output="unicycle",
    )
    sizes = (len(names), 32, 16, 2)
    layers = [(rng.normal(0, 1.5, (sizes[k + 1], sizes[k])), rng.normal(0, 0.5, sizes[k + 1])) for k in range(3)]
    folder = tmp_path / "unicycle"
    save_actor_checkpoint(folder / "policy.safetensors", spec, layers)
    return folder


def policies(tmp_path: Path) -> list[str]:
    return ["follower", "leader", str(unicycle_policy(tmp_path))]


@pytest.mark.skipif(CC is None, reason="needs the system C compiler")
def test_the_c_policy_matches_the_numpy_actor_on_10000_observations(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    for k, policy in enumerate(policies(tmp_path)):
        exported = load_exportable(policy)
        folder = output_folder(tmp_path / f"c{k}")
        write_c(exported, folder)
        library = folder / "libpolicy.so"
        compiled = subprocess.run(
            [
                CC,
                "-std=c99",
                "-Wall",
                "-Werror",
                "-O2",
                "-shared",
                "-fPIC",
                "-o",
                str(library),
                str(folder / "policy.c"),
            ],
            capture_output=True,
            text=True,
        )
        assert compiled.returncode == 0, compiled.stderr
        forward = ctypes.CDLL(str(library)).khepera_policy_forward
        pointer = ctypes.POINTER(ctypes.c_float)
        observations = random_observations(exported.spec.observation_names, rng)
        expected = load_actor_checkpoint(exported.source)(observations.astype(np.float64))
        wheels = np.zeros((SAMPLES, 2), dtype=np.float32)
        for row in range(SAMPLES):
            assert forward(observations[row].ctypes.data_as(pointer), wheels[row].ctypes.data_as(pointer)) == 0
        difference = np.abs(wheels - expected).max()
        assert difference <= TOLERANCE, (policy, difference)
        assert np.abs(expected).max() > 0.05  # the outputs cover the wheel range, not only zeros
        bad = observations[0].copy()
        bad[1] = np.nan
        assert forward(bad.ctypes.data_as(pointer), wheels[0].ctypes.data_as(pointer)) == -1
        assert wheels[0].tolist() == [0.0, 0.0]


@pytest.mark.skipif(CC is None, reason="needs the system C compiler")
def test_the_c_observation_reads_ir_and_features_as_the_lab_does(tmp_path: Path) -> None:
    exported = load_exportable("leader")
    folder = output_folder(tmp_path / "leader")
    write_c(exported, folder)
    library = folder / "libpolicy.so"
    subprocess.run(
        [CC, "-std=c99", "-Wall", "-Werror", "-shared", "-fPIC", "-o", str(library), str(folder / "policy.c")],
        check=True,
    )
    lib = ctypes.CDLL(str(library))
    lib.khepera_ir_distance.restype = ctypes.c_float
    lib.khepera_ir_distance.argtypes = [ctypes.c_float]
    raws = np.random.default_rng(1).uniform(-20, 1100, 5000).astype(np.float32)
    ours = np.array([lib.khepera_ir_distance(float(r)) for r in raws])
    assert np.abs(ours - IRResponse().distance_from_raw(raws.astype(np.float64))).max() < 1e-6
    observe = lib.khepera_policy_observe
    observe.argtypes = [
        ctypes.c_float,
        ctypes.c_float,
        ctypes.c_float,
        ctypes.POINTER(ctypes.c_float),
        ctypes.POINTER(ctypes.c_float),
    ]
    raw = np.array([120, 1010, 500, 220, 120, 990, 120, 180], dtype=np.float32)
    obs = np.zeros(len(exported.spec.observation_names), dtype=np.float32)
    pointer = ctypes.POINTER(ctypes.c_float)
    assert observe(0.5, 0.8, 0.3, raw.ctypes.data_as(pointer), obs.ctypes.data_as(pointer)) == len(obs)
    distances = IRResponse().distance_from_raw(raw.astype(np.float64))
    expected = {"e": 0.5, "d": 0.8, "d_fine": 0.8, "d_s": 0.3, **{f"ir_{k}": distances[k] for k in range(8)}}
    assert obs.tolist() == pytest.approx([expected[n] for n in exported.spec.observation_names], abs=1e-6)


def test_the_onnx_policy_matches_the_numpy_actor_on_10000_observations(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    for k, policy in enumerate(policies(tmp_path)):
        exported = load_exportable(policy)
        (path,) = write_onnx(exported, output_folder(tmp_path / f"onnx{k}"))
        model = onnx.load(str(path))
        onnx.checker.check_model(model)
        metadata = {p.key: p.value for p in model.metadata_props}
        assert json.loads(metadata["observation_names"]) == list(exported.spec.observation_names)
        assert json.loads(metadata["output_names"]) == ["v_left", "v_right"]
        session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        assert [i.name for i in session.get_inputs()] == [INPUT] and [o.name for o in session.get_outputs()] == [OUTPUT]
        observations = random_observations(exported.spec.observation_names, rng)
        (wheels,) = session.run(None, {INPUT: observations})
        expected = load_actor_checkpoint(exported.source)(observations.astype(np.float64))
        assert wheels.shape == (SAMPLES, 2)
        difference = np.abs(wheels - expected).max()
        assert difference <= TOLERANCE, (policy, difference)


@pytest.mark.skipif(CC is None, reason="needs the system C compiler")
def test_the_export_command_writes_c_that_compiles_with_werror(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "policy_c"
    assert main(["export", "follower", "--format", "c", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["policy.c", "policy.h"]
    compiled = subprocess.run(
        [CC, "-std=c99", "-Wall", "-Werror", "-c", str(out / "policy.c"), "-o", str(tmp_path / "policy.o")],
        capture_output=True,
        text=True,
    )
    assert compiled.returncode == 0, compiled.stderr
    source = (out / "policy.c").read_text()
    assert "malloc" not in source and "static const float weight_0" in source
    header = (out / "policy.h").read_text()
    assert "#define KHEPERA_POLICY_INPUTS 11" in header and "#define KHEPERA_POLICY_TAKES_D_S 0" in header
    assert str(tmp_path) not in source + header  # nothing of this machine in the files
    assert main(["export", "follower", "--format", "onnx", "--out", str(out)]) == 0
    assert "policy.onnx" in capsys.readouterr().out


def hostile_folders(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """Policy folders that must be refused, and the words of each refusal."""
    names = ("e", "d")
    spec = ActorSpec(names, (-3.0, 0.0), (3.0, 1.0), (3.0, 1.0), (4,), 0.1)
    rng = np.random.default_rng(0)
    good = [(rng.normal(size=(4, 2)), rng.normal(size=4)), (rng.normal(size=(2, 4)), rng.normal(size=2))]
    folders: dict[str, tuple[Path, str]] = {}
    shapes = [(rng.normal(size=(4, 3)), rng.normal(size=4)), good[1]]
    folders["shapes"] = (
        save_actor_checkpoint(tmp_path / "shapes" / "policy.safetensors", spec, shapes).parent,
        "layer 0 has weight",
    )
    nan = [(good[0][0].copy(), good[0][1]), good[1]]
    nan[0][0][1, 1] = np.nan
    folders["nan"] = (save_actor_checkpoint(tmp_path / "nan" / "policy.safetensors", spec, nan).parent, "NaN")
    huge_spec = ActorSpec(names, (-3.0, 0.0), (3.0, 1.0), (3.0, 1.0), (100_000,), 0.1)
    folders["huge"] = (
        save_actor_checkpoint(tmp_path / "huge" / "policy.safetensors", huge_spec, good).parent,
        "hidden sizes",
    )
    wide = ActorSpec(names, (-3.0, 0.0), (3.0, 1.0), (3.0, 1.0), (1024, 1024), 0.1)
    big = [
        (np.zeros((1024, 2)), np.zeros(1024)),
        (np.zeros((1024, 1024)), np.zeros(1024)),
        (np.zeros((2, 1024)), np.zeros(2)),
    ]
    folders["too many"] = (
        save_actor_checkpoint(tmp_path / "big" / "policy.safetensors", wide, big).parent,
        "parameters",
    )
    path_names = ActorSpec(("e", "../../etc/passwd"), (-3.0, 0.0), (3.0, 1.0), (3.0, 1.0), (4,), 0.1)
    folders["names"] = (
        save_actor_checkpoint(tmp_path / "names" / "policy.safetensors", path_names, good).parent,
        "unknown policy inputs",
    )
    quote = ActorSpec(('e"; system("rm -rf /"); "',), (0.0,), (1.0,), (1.0,), (4,), 0.1)
    folders["quote"] = (
        save_actor_checkpoint(tmp_path / "quote" / "policy.safetensors", quote, good).parent,
        "unknown policy inputs",
    )
    (tmp_path / "empty").mkdir()
    folders["empty"] = (tmp_path / "empty", "no DDPG policy")
    return folders


def test_a_hostile_policy_folder_gets_one_line_and_nothing_is_written(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(ExportError, match="parameters"):  # the bound, where the loader's own checks pass
        hostile = hostile_folders(tmp_path / "policies")
        load_exportable(hostile["too many"][0])
    for kind, (folder, words) in hostile.items():
        for form in ("c", "onnx"):
            out = tmp_path / "out" / kind / form
            before = sorted(p for p in tmp_path.rglob("*"))
            assert main(["export", str(folder), "--format", form, "--out", str(out)]) == 2, kind
            error = capsys.readouterr().err
            assert error.count("\n") == 1 and words in error, (kind, error)
            assert sorted(p for p in tmp_path.rglob("*")) == before, kind  # nothing written, --out not even made


def test_export_writes_only_inside_out(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    out.mkdir()
    outside = tmp_path / "outside.c"
    outside.write_text("keep me")
    (out / "policy.c").symlink_to(outside)  # a planted link must be replaced, not followed
    assert main(["export", "follower", "--format", "c", "--out", str(out)]) == 0
    assert outside.read_text() == "keep me"
    assert not (out / "policy.c").is_symlink() and "khepera_policy_forward" in (out / "policy.c").read_text()
    assert sorted(p.name for p in out.iterdir()) == ["policy.c", "policy.h"]  # no temporary files left
    assert main(["export", "follower", "--format", "c", "--out", str(outside)]) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert outside.read_text() == "keep me"
    with pytest.raises(ExportError, match="not a plain name"):
        from khepera_lab.deploy.policy import write_inside

        write_inside(out, "../escape.c", b"x")
    assert not (tmp_path / "escape.c").exists()
