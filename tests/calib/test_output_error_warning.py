"""quantization.output_error carries a warning (and the compile says it) when the INT8 model's
outputs are far from FP32's (``quantize.INT8_ERROR_WARNING``)."""

import math

from lsc.calib.quantize import INT8_ERROR_WARNING, QuantConfig, _output_error
from lsc.compiler.summary import format_quantization


def _err(value):
    said: list[str] = []
    out = _output_error({"error": value, "error_before_bc": 5.6}, QuantConfig(), ["a", "b"],
                        said.append)
    return out, said


def test_a_broken_int8_model_is_warned_about_in_the_report_and_the_summary():
    out, said = _err(1.13)
    assert out["int8_vs_fp32"] == 1.13 and out["eval_ids"] == ["a", "b"]
    assert "1.13 > 0.5" in out["warning"] and "--reconstruct" in out["warning"]
    assert said == [f"quantization: warning: {out['warning']}"]
    text = format_quantization({"output_error": out, "fix_pos_method": "minmse"})
    assert text.splitlines()[-1] == f"quantization: warning: {out['warning']}"


def test_no_warning_at_or_below_the_threshold_and_one_for_nan():
    for v in (0.05, INT8_ERROR_WARNING):
        out, said = _err(v)
        assert "warning" not in out and said == []
        assert "warning" not in format_quantization({"output_error": out})
    out, said = _err(math.nan)
    assert "warning" in out and len(said) == 1
    out, said = _err(None)            # no held-out image to measure on
    assert "warning" not in out and said == []


def test_the_advice_does_not_suggest_a_reconstruction_that_already_ran():
    out = _output_error({"error": 1.13, "error_before_bc": 5.6},
                        QuantConfig(reconstruct=True), ["a"], lambda _: None)
    assert "--reconstruct" not in out["warning"] and "reconstructed" in out["warning"]
