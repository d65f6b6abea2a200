"""Devices: one parser (``resolve_device``), the device in provenance, CPU loading of any
artifact without touching CUDA, one-line CLI errors, and the GPU check's skip."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import CONTINUOUS, ROOT, TINY, run_python

import jumpstart_zoo as jz
from jumpstart_zoo.artifacts.files import validate_provenance
from jumpstart_zoo.devices import resolve_device, valid_devices
from jumpstart_zoo.errors import ArtifactError, DeviceError, JumpStartZooError

CUDA = torch.cuda.is_available()
no_cuda = pytest.mark.skipif(CUDA, reason="checks the errors of a machine without CUDA")
BIN = Path(sys.executable).parent
ACT_TINY = {"batch_size": 8, "model": {"dim_model": 16, "n_heads": 2, "dim_feedforward": 32,
                                       "n_encoder_layers": 1, "n_vae_encoder_layers": 1,
                                       "latent_dim": 4}}


def _cli(exe: str, *args: object) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / exe), *map(str, args)], capture_output=True, text=True,
                          timeout=300)


def _one_line_error(r: subprocess.CompletedProcess, *needles: str) -> None:
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


@pytest.mark.parametrize(("text", "expected"), [
    ("cpu", "cpu:0"), ("CPU", "cpu:0"), ("cpu:0", "cpu:0"), (" cpu ", "cpu:0"), (None, "cpu:0"),
    ("auto", "cuda:0" if CUDA else "cpu:0"), ("AUTO", "cuda:0" if CUDA else "cpu:0"),
])
def test_resolve_device_valid(text, expected):
    assert resolve_device(text) == expected


@pytest.mark.parametrize("text", ["bogus", "gpu", "", "cuda:x", "cuda:-1", "cpu:1", "cuda:0:1",
                                  "cuda0", "mps", 3])
def test_resolve_device_invalid_names_value_and_choices(text):
    with pytest.raises(DeviceError) as info:
        resolve_device(text)
    err = info.value
    assert isinstance(err, ValueError) and isinstance(err, JumpStartZooError)
    assert err.value == text and err.choices == valid_devices()
    assert repr(text) in str(err) and "'auto', 'cpu'" in str(err)


@no_cuda
@pytest.mark.parametrize("text", ["cuda", "cuda:0", "CUDA:1"])
def test_cuda_without_cuda_is_an_error(text):
    with pytest.raises(DeviceError, match="CUDA is not available") as info:
        resolve_device(text)
    assert info.value.choices == ["auto", "cpu"]


@pytest.mark.skipif(not CUDA, reason="needs CUDA")
def test_cuda_index_out_of_range():
    n = torch.cuda.device_count()
    assert resolve_device("cuda") == "cuda:0" and resolve_device(f"cuda:{n - 1}") == f"cuda:{n - 1}"
    with pytest.raises(DeviceError, match=f"has {n} CUDA device"):
        resolve_device(f"cuda:{n}")


def test_train_records_device_in_provenance(minari_dir, tmp_path):
    from jumpstart_zoo.chunked.train import train_chunked
    from jumpstart_zoo.train.d3rlpy_run import export_run, train

    runs = {"bc": train("bc", CONTINUOUS, n_steps=2, d3rlpy_kwargs=dict(TINY), device="cpu"),
            "act": train_chunked("act", CONTINUOUS, n_steps=2, fixed=ACT_TINY, device="cpu")}
    for name, run in runs.items():
        assert run.device == "cpu:0"
        prov = json.loads((export_run(run, tmp_path / name) / "provenance.json").read_text())
        assert prov["device"] == "cpu:0"
        validate_provenance(prov, name)
    for good in ("cuda:0", "cuda", "cpu:0", None):
        validate_provenance({**prov, "device": good}, "p")
    for bad in ("gpu", "cuda:", 5, ["cpu"], "cpu:0; rm"):
        with pytest.raises(ArtifactError, match="provenance device"):
            validate_provenance({**prov, "device": bad}, "p")


def test_bad_device_fails_before_any_work():
    from jumpstart_zoo.chunked.train import train_chunked
    from jumpstart_zoo.train.d3rlpy_run import train
    from jumpstart_zoo.train.pipeline import train_and_publish

    # the dataset does not exist: the device is refused first, so nothing was loaded
    with pytest.raises(DeviceError, match="'bogus'"):
        train("bc", "no-such-dataset", n_steps=2, device="bogus")
    with pytest.raises(DeviceError, match="'bogus'"):
        train_chunked("act", "no-such-dataset", n_steps=2, device="bogus")
    with pytest.raises(DeviceError, match="'cuda:9'" if CUDA else "CUDA is not available"):
        train_and_publish("bc", "no-such-dataset", steps=2, device="cuda:9")


@pytest.fixture(scope="module")
def zoo(minari_dir, tmp_path_factory):
    """A zoo with one d3rlpy (BC) and one chunked (ACT) policy trained 2 steps on the CPU."""
    from jumpstart_zoo.chunked.train import train_chunked
    from jumpstart_zoo.train.d3rlpy_run import export_run, train

    base = tmp_path_factory.mktemp("devices")
    runs = [export_run(train("bc", CONTINUOUS, n_steps=2, d3rlpy_kwargs=dict(TINY)), base / "bc"),
            export_run(train_chunked("act", CONTINUOUS, n_steps=2, fixed=ACT_TINY), base / "act")]
    jz.publish(runs, zoo=base / "zoo")
    return base / "zoo"


LOAD_ON_CPU = """
import json, sys
import numpy as np, torch
calls = []
real = torch.cuda._lazy_init
def spy():
    calls.append(1)
    return real()
torch.cuda._lazy_init = spy  # every CUDA context creation goes through here
import jumpstart_zoo as jz
out = {}
for pid in sys.argv[2:]:
    policy = jz.load(pid, zoo=sys.argv[1], device="cpu")
    obs = np.zeros((3, *policy.config["observation_shape"]), dtype=np.float32)
    out[pid] = np.asarray(policy.act(obs)).shape
print(json.dumps({"initialized": torch.cuda.is_initialized(), "lazy_init_calls": len(calls),
                  "shapes": out}))
"""


def test_load_on_cpu_never_touches_cuda(zoo):
    ids = ["bc/demo-invertedpendulum-expert/seed-0", "act/demo-invertedpendulum-expert/seed-0"]
    r = run_python(LOAD_ON_CPU, [str(zoo), *ids], env={"CUDA_VISIBLE_DEVICES": ""})
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout.strip().splitlines()[-1])
    assert doc == {"initialized": False, "lazy_init_calls": 0,
                   "shapes": {pid: [3, 1] for pid in ids}}


def test_load_device_choices(zoo):
    pid = "act/demo-invertedpendulum-expert/seed-0"
    policy = jz.load(pid, zoo=zoo, device="auto")
    assert next(policy.model.parameters()).device.type == ("cuda" if CUDA else "cpu")
    with pytest.raises(DeviceError, match="'bogus'"):
        jz.load(pid, zoo=zoo, device="bogus")
    if not CUDA:
        with pytest.raises(DeviceError, match="CUDA is not available"):
            jz.load(pid, zoo=zoo, device="cuda")


@pytest.mark.parametrize("device", ["bogus", pytest.param("cuda", marks=no_cuda)])
def test_cli_device_errors_are_one_line(zoo, device):
    needle = f"device '{device}'"
    _one_line_error(_cli("jumpstart-zoo", "train", "-a", "bc", "-d", CONTINUOUS, "--steps", "2",
                         "--no-eval", "--zoo", zoo, "--device", device), needle, "'cpu'")
    _one_line_error(_cli("jumpstart-eval", "run", "bc/demo-invertedpendulum-expert/seed-0",
                         "--zoo", zoo, "--episodes", "1", "--device", device), needle)
    _one_line_error(_cli("jumpstart-eval", "batch", "--zoo", zoo, "--device", device), needle)
    if device == "bogus":
        _one_line_error(_cli("jumpstart-zoo", "sweep", "-a", "bc", "-d", CONTINUOUS, "--trials",
                             "1", "--zoo", zoo, "--device", device), needle)
        _one_line_error(_cli("jumpstart-zoo", "retrain-p95", "-a", "bc", "-d", CONTINUOUS,
                             "--zoo", zoo, "--device", device), needle)


def test_gpu_check_skips_without_cuda_or_passes_with_it(tmp_path):
    r = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu_check.py"), "--steps", "2",
                        "--batch", "4"], capture_output=True, text=True, timeout=900, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    if not CUDA:
        assert doc["skipped"] is True and "CUDA is not available" in doc["reason"]
        return
    assert doc["skipped"] is False
    for result in doc["results"].values():
        assert result["allclose"] and result["provenance_device"] == "cuda:0"
        assert result["gpu_steps_per_s"] > 0 and result["cpu_steps_per_s"] > 0


def test_ray_trial_device_maps_a_cuda_job_to_cuda_0_and_the_rest_to_cpu():
    """Only the mapping: Ray shows a GPU trial only its own GPU, as cuda:0, whatever the driver's
    index was. No Ray trial trains on a GPU in this test (this machine has none); training on
    CUDA itself is checked by benchmarks/gpu_check.py and the CUDA-only tests where CUDA exists."""
    from jumpstart_zoo.train.ray_sweep import _trial_device

    assert _trial_device({"device": "cuda:3"}) == "cuda:0"
    assert _trial_device({"device": "cpu:0"}) == "cpu:0" and _trial_device({}) == "cpu:0"
