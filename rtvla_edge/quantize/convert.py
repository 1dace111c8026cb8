"""One graph of an fp32 bundle at a reduced precision: the pass that makes it, and what its manifest
entry and ONNX metadata then say.

    fp32 -> copied    fp16 -> convert_fp16    driving int8 -> quantize_driving_int8 (calibrated)
    decoder int8/int4 -> rebuilt fused from the checkpoint's weights (quantize_decoder), or the traced
                         graph's MatMuls as MatMulNBits where it cannot be fused
    resampler int8/int4 -> MatMulNBits
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import onnx

from rtvla_edge.core.errors import PrecisionError
from rtvla_edge.exporters.fused_decoder import describe_fused
from rtvla_edge.quantize.calibration import Calibration
from rtvla_edge.quantize.candidates import ONNXRUNTIME_CPU, CandidateBackend
from rtvla_edge.quantize.language import DECODER_LAYOUT, quantize_decoder, quantize_weights

SWEEP_REFERENCE_SAMPLES = 8  # calibration frames the driving search measures on (the gates use others)


@dataclass(frozen=True)
class DecoderSource:
    """What a reduced-precision decoder is rebuilt from (its fused graph is built from weights, not
    derived from the traced fp32 graph): the checkpoint's decoder and the bundle's language contract."""

    decoder: object  # rtvla_edge.models.decoder.Decoder
    max_positions: int
    kept_ids: tuple[int, ...] | None
    opset: int  # the fp32 export's: the fused graph keeps it
    recipe: dict | None = None  # quantize_weights' options; None: language.DECODER_RECIPES (the chosen one)

    @classmethod
    def of(cls, decoder, fp32) -> "DecoderSource":
        from rtvla_edge.runtime.vocabulary import bundle_vocabulary

        vocab = bundle_vocabulary(fp32.root, fp32.language)
        return cls(decoder, int(fp32.language["max_positions"]), None if vocab is None else tuple(vocab.ids),
                   int(fp32.manifest["opset"]))


def describe_graph(entry: dict, precision: str, recipe: dict) -> None:
    """A converted graph's manifest entry: its precision, recipe and, for a fused decoder, the attention
    it runs and the narrower attention_mask it takes."""
    entry["precision"], entry["recipe"] = precision, recipe
    if recipe.get("layout") == DECODER_LAYOUT:
        describe_fused(entry)


def convert_graph(graph: str, precision: str, src: Path | None, dst: Path, calibration: Calibration | None,
                  limits: dict, *, decoder: DecoderSource | None = None, reduce_range: bool | None = None,
                  candidates: tuple[CandidateBackend, ...] = (ONNXRUNTIME_CPU,)) -> dict:
    """Write `dst` as `src` at `precision`; returns the recipe the manifest records. An int8/int4
    decoder is rebuilt from `decoder` in the fused layout (quantize/language.quantize_decoder);
    reduce_range: the int8 driving graph's 7-bit weights (None: chosen for this CPU); candidates:
    the backends its sensitivity search measures on (quantize/candidates.for_target).
    src may be None for a fused decoder, which is built from `decoder`'s weights alone."""
    if precision == "fp32":
        shutil.copyfile(src, dst)
        return {"precision": "fp32"}
    if precision == "fp16":
        from rtvla_edge.quantize.fp16 import convert_fp16

        return convert_fp16(src, dst)
    if graph == "driving":
        if precision != "int8":
            raise PrecisionError(f"driving graph: {precision} is not on its ladder (fp32, fp16, int8)")
        from rtvla_edge.quantize.driving import quantize_driving_int8

        feeds = calibration.feeds()
        return quantize_driving_int8(src, dst, feeds, reference_feeds=feeds[:SWEEP_REFERENCE_SAMPLES],
                                     limits=limits, reduce_range=reduce_range,  # the gate's driving bounds
                                     candidates=candidates)
    bits = {"int8": 8, "int4": 4}[precision]
    why_not = None
    if graph == "decoder":
        from rtvla_edge.exporters.fused_decoder import unfusable_reason

        if decoder is None:
            raise PrecisionError(f"decoder graph at {precision}: the fused graph is built from the checkpoint's "
                                 f"decoder, and none was given")
        why_not = unfusable_reason(decoder.decoder.cfg.transformer)
        if why_not is None:
            model, recipe = quantize_decoder(decoder.decoder, bits, max_positions=decoder.max_positions,
                                             kept_ids=decoder.kept_ids, opset=decoder.opset, recipe=decoder.recipe)
            onnx.save_model(model, str(dst))
            return {"precision": precision, **recipe}
    if src is None:
        raise PrecisionError(f"{graph} graph at {precision}: {why_not or 'no fp32 graph to quantize'}; expected the "
                             f"fp32 graph to quantize")
    model = onnx.load(str(src))
    recipe = quantize_weights(model, bits)
    if why_not is not None:  # the traced decoder, quantized alike; the recipe says why (slower, not wrong)
        recipe = {"layout": f"traced: {why_not}", **recipe}
    onnx.save_model(model, str(dst))
    return {"precision": precision, **recipe}


def set_precision_metadata(path: Path, precision: str) -> None:
    """Record the graph's precision; drop the fp32 manifest's digest (the derived manifest binds anew)."""
    from rtvla_edge.runtime.binding import BINDING_KEY

    model = onnx.load(str(path))
    props = {p.key: p.value for p in model.metadata_props if p.key != BINDING_KEY}
    props["rtvla_edge.precision"] = precision
    del model.metadata_props[:]
    for key, value in props.items():
        model.metadata_props.add(key=key, value=value)
    onnx.save_model(model, str(path))
