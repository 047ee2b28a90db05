import numpy as np
import pytest
import torch

from crowdpilot.errors import ConfigError
from crowdpilot.learning.dagger_config import DaggerConfig
from crowdpilot.policy import runtime
from crowdpilot.policy.checkpoint import save_checkpoint
from crowdpilot.policy.model import HierarchicalPolicy, PolicyConfig, act
from crowdpilot.policy.runtime import TorchPolicy, cpu_has_bf16, load_driver, prepacked_stem

SMALL = PolicyConfig(image_height=48, image_width=64, crop_top=8, hidden=32)
NEEDS_BF16 = pytest.mark.skipif(not cpu_has_bf16(), reason="this CPU has no bfloat16 units (AVX512-BF16 or AMX)")


def _model_with_batchnorm_statistics() -> HierarchicalPolicy:
    """A policy whose batch norms are not the identity (as after ImageNet or any training)."""
    torch.manual_seed(0)
    m = HierarchicalPolicy(SMALL)
    g = torch.Generator().manual_seed(1)
    for bn in (mod for mod in m.modules() if isinstance(mod, torch.nn.BatchNorm2d)):
        bn.running_mean.copy_(0.2 * torch.randn(bn.num_features, generator=g))
        bn.running_var.copy_(0.5 + torch.rand(bn.num_features, generator=g))
        bn.weight.data.copy_(0.5 + torch.rand(bn.num_features, generator=g))
        bn.bias.data.copy_(0.1 * torch.randn(bn.num_features, generator=g))
    return m.eval()


def _reference(m, frames):
    with torch.no_grad():
        return [t.softmax(-1) for t in m(frames)]


def test_bf16_runtime_is_refused_where_the_cpu_emulates_bfloat16(monkeypatch):
    """Emulated bfloat16 runs 18x slower than float32: the runtime says so instead (run everywhere)."""
    monkeypatch.setattr(runtime, "cpu_has_bf16", lambda: False)
    with pytest.raises(ConfigError, match="needs a CPU with bfloat16 support"):
        TorchPolicy(_model_with_batchnorm_statistics(), "torch-bf16")


@NEEDS_BF16
def test_bf16_runtime_folds_batchnorm_and_stays_close_to_float32():
    m = _model_with_batchnorm_statistics()
    frames = torch.randint(0, 256, (6, 48, 64, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(2))
    fast = TorchPolicy(m, "torch-bf16")
    assert not any(isinstance(mod, torch.nn.BatchNorm2d) for mod in fast.graph.modules())
    convs = [mod for mod in fast.graph.convs.modules() if hasattr(mod, "weight")]
    assert len(convs) == 20 and {c.weight.dtype for c in convs} == {torch.bfloat16}  # ResNet-18: 20 convolutions
    got = fast.probabilities(frames)
    for a, b in zip(got, _reference(m, frames), strict=True):
        assert a.dtype == torch.float32 and a.shape == b.shape
        torch.testing.assert_close(a.sum(-1), torch.ones(a.shape[:-1]))
        assert float((a - b).abs().max()) < 2e-2
    # the model it was made from is untouched
    assert any(isinstance(mod, torch.nn.BatchNorm2d) for mod in m.modules())
    assert next(m.parameters()).dtype == torch.float32


def test_no_prepacked_stem_where_the_cpu_emulates_bfloat16(monkeypatch):
    """No bfloat16 units: no prepacked stem, callers run the float32 one (run everywhere)."""
    monkeypatch.setattr(runtime, "cpu_has_bf16", lambda: False)
    assert prepacked_stem(_model_with_batchnorm_statistics()) is None


@NEEDS_BF16
def test_prepacked_stem_gives_the_stems_features_and_leaves_the_model_as_it_was():
    m = _model_with_batchnorm_statistics().train()  # as a model is while training: the stem stays eval
    before = {k: v.clone() for k, v in m.state_dict().items()}
    frames = torch.randint(0, 256, (5, 48, 64, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(3))
    stem = prepacked_stem(m)
    assert stem is not None
    convs = [mod for mod in stem.modules() if hasattr(mod, "weight")]
    assert len(convs) == 15 and {c.weight.dtype for c in convs} == {torch.bfloat16}  # conv1, layer1..layer3
    with torch.no_grad():
        got, ref = stem(frames), m.stem_features(frames)
    assert got.dtype == torch.float32 and got.shape == ref.shape
    assert float((got - ref).abs().max() / ref.abs().max()) < 3e-2
    assert m.training and all(torch.equal(v, before[k]) for k, v in m.state_dict().items())


def test_torch_runtime_decides_exactly_as_act():
    m = _model_with_batchnorm_statistics()
    frame = np.random.default_rng(3).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    assert TorchPolicy(m, "torch")(frame) == act(m, frame)


@pytest.mark.parametrize("name", ["torch", "onnx", pytest.param("torch-bf16", marks=NEEDS_BF16)])
def test_load_driver_runs_every_runtime_but_the_compiled_one(tmp_path, name):
    m = _model_with_batchnorm_statistics()
    save_checkpoint(tmp_path / "p.pt", m)
    frame = np.random.default_rng(4).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    ref = act(m, frame)
    learner, cfg = load_driver(tmp_path / "p.pt", name)
    out = learner(frame, None)
    assert cfg == SMALL
    np.testing.assert_allclose(out.meta_probs, ref.meta_probs, atol=2e-2)
    assert len(out.steer_probs) == SMALL.bins.n_steer and len(out.speed_probs) == SMALL.bins.n_speed


def test_unknown_runtime_is_refused_by_name():
    with pytest.raises(ConfigError, match="dagger.inference"):
        DaggerConfig(inference="tensorrt")
    with pytest.raises(ValueError, match="unknown PyTorch runtime 'onnx'"):
        TorchPolicy(_model_with_batchnorm_statistics(), "onnx")


@pytest.mark.slow
def test_compiled_runtime_matches_float32():
    """torch.compile takes about half a minute; benchmarks/train_speed.py runs it every time."""
    m = _model_with_batchnorm_statistics()
    frames = torch.randint(0, 256, (1, 48, 64, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(5))
    got = TorchPolicy(m, "torch-compile").probabilities(frames)
    for a, b in zip(got, _reference(m, frames), strict=True):
        assert float((a - b).abs().max()) < 2e-2


@pytest.mark.parametrize("caps, onednn, expected", [
    ({"avx512_bf16": False, "amx_bf16": False}, True, False),  # AVX512 without BF16: oneDNN emulates it
    ({"avx512_bf16": True, "amx_bf16": False}, True, True),
    ({"avx512_bf16": False, "amx_bf16": True}, True, True),
    ({"avx512_bf16": False, "amx_bf16": True}, False, False),
])
def test_bfloat16_counts_only_where_the_cpu_has_bfloat16_units(monkeypatch, caps, onednn, expected):
    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: caps)
    monkeypatch.setattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: onednn)
    assert cpu_has_bf16() is expected
