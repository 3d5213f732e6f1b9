"""lsc.models.training.init_onnx: an export's initializers load back into the torch model."""

from __future__ import annotations

import numpy as np
import onnx
import onnx.numpy_helper
import pytest
import torch

from lsc.errors import LscInputError
from lsc.ir.ort import make_session
from lsc.models.export import YOLO_OUTPUTS, export_onnx
from lsc.models.init import single_thread
from lsc.models.training.init_onnx import state_dict_from_onnx
from lsc.models.training.train import TrainConfig, train
from lsc.models.yolov8_seg import build_yolov8_seg

TINY = dict(nc=2, attention="additive", width=0.0625, calib_size=64)


def tiny(act: str, seed: int):
    return build_yolov8_seg("n", act=act, seed=seed, **TINY)


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    path = tmp_path_factory.mktemp("init_onnx") / "src.onnx"
    export_onnx(tiny("hardswish", seed=7), path, (1, 3, 64, 64), input_names=["images"],
                output_names=YOLO_OUTPUTS)
    return path


def run(path, x: np.ndarray) -> list[np.ndarray]:
    return make_session(str(path)).run(None, {"images": x})


def test_loaded_weights_reexport_to_the_same_outputs(source, tmp_path):
    model = tiny("hardswish", seed=0)  # a different seed: every weight differs before loading
    model.load_state_dict(state_dict_from_onnx(source, model))
    export_onnx(model, tmp_path / "back.onnx", (1, 3, 64, 64), input_names=["images"],
                output_names=YOLO_OUTPUTS)
    x = np.random.default_rng(0).random((1, 3, 64, 64), dtype=np.float32)
    for a, b in zip(run(source, x), run(tmp_path / "back.onnx", x)):
        assert np.abs(a - b).max() == 0.0
    assert (tmp_path / "back.onnx").read_bytes() == source.read_bytes()


def test_weights_load_into_a_silu_model_of_the_same_layout(source):
    model = tiny("silu", seed=0)
    state = state_dict_from_onnx(source, model)
    model.load_state_dict(state)
    inits = {t.name: onnx.numpy_helper.to_array(t) for t in onnx.load(str(source)).graph.initializer}
    assert np.array_equal(model.b0.conv.weight.detach().numpy(), inits["b0.conv.weight"])
    assert np.array_equal(model.head.proto.cv3.bn.running_var.numpy(), inits["head.proto.cv3.bn.running_var"])
    x = torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    with torch.no_grad(), single_thread():
        silu = model.eval()(x)[0]
    hs = run(source, x.numpy())[0]
    assert not np.allclose(silu.numpy(), hs, atol=1e-3)  # the activation is the target model's


def test_mismatches_are_input_errors(source, tmp_path):
    with pytest.raises(LscInputError, match="--init-onnx: no ONNX file"):
        state_dict_from_onnx(tmp_path / "missing.onnx", tiny("silu", 0))
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(LscInputError, match="not a readable ONNX model"):
        state_dict_from_onnx(tmp_path / "junk.onnx", tiny("silu", 0))
    wider = build_yolov8_seg("n", act="silu", seed=0, nc=2, attention="additive", width=0.125, calib_size=64)
    with pytest.raises(LscInputError, match=r"b1\.conv\.weight is \(8, 8, 3, 3\) in .*expects \(16, 8, 3, 3\)"):
        state_dict_from_onnx(source, wider)
    no_attention = build_yolov8_seg("n", act="silu", seed=0, nc=2, attention=None, width=0.0625, calib_size=64)
    with pytest.raises(LscInputError, match="parameters this model lacks .first 'a12.fc1.bias'"):
        state_dict_from_onnx(source, no_attention)
    more = build_yolov8_seg("n", act="silu", seed=0, nc=3, attention="additive", width=0.0625, calib_size=64)
    with pytest.raises(LscInputError, match=r"head\.cv3\.0\.2\.weight is \(2, "):
        state_dict_from_onnx(source, more)


def test_train_warm_starts_from_an_onnx(source, tmp_path):
    base = dict(imgsz=64, epochs=1, batch=4, train_images=4, val_images=2, test_images=0, width=0.0625,
                val_every=1, threads=1, min_warmup_iters=1, warmup_bias_lr=1e-12)
    msgs = []
    # lr0 ~ 0 and a spent time limit: one batch, so the exported EMA is the loaded weights
    out = train(TrainConfig(out=str(tmp_path / "a"), seed=5, lr0=1e-12, time_limit_min=1e-6, act="silu",
                            init_onnx=str(source), **base), log=msgs.append)
    assert any(m.startswith(f"initialized weights from {source}") for m in msgs)
    src = {t.name: onnx.numpy_helper.to_array(t) for t in onnx.load(str(source)).graph.initializer}
    got = {t.name: onnx.numpy_helper.to_array(t) for t in onnx.load(str(out)).graph.initializer}
    convs = [k for k in src if k.endswith("conv.weight")]
    assert convs and all(np.allclose(src[k], got[k], rtol=0, atol=1e-6) for k in convs)
    with pytest.raises(LscInputError, match="not both"):
        train(TrainConfig(out=str(tmp_path / "b"), init_onnx=str(source), init_weights="x.pt", **base),
              log=lambda s: None)
    assert not (tmp_path / "b").exists()
