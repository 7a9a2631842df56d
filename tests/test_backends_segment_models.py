"""GroundingDINO and Florence-2 detectors: tiny random-weight models saved, loaded offline,
run through the real segmentation code and through ``cast-sim export``.

Random weights give arbitrary boxes. GroundingDINO scores every query, so thresholds of
zero make it detect deterministically. A random Florence-2 decoder repeats one token,
which parses into no usable box: that must be a clean one-line error, and a second run
wraps the real ``generate`` to return a scripted answer, so that the parsing of
``label<loc_..>x4`` into pixel boxes, masks and scene.json labels is checked exactly.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from test_backends_e2e import FAST, _base, _scene_json, runner, small  # noqa: F401  (small: fixture)
from test_backends_segment import _save_sam

from cast_sim.backends.segment import (
    SegmentModelOptions,
    _phrase_spans,
    detect_boxes,
    segment_photo,
)
from cast_sim.cli import app
from cast_sim.errors import BackendError

H, W = 48, 64
WORDS = ["mug", "plate", "bowl", "book", "coffee"]
WORD_ID0 = 200  # the id of WORDS[0] in the tiny GroundingDINO vocabulary


def _save_grounding_dino(folder: Path) -> Path:
    import torch
    from transformers import (
        BertTokenizer,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessorPil,
        GroundingDinoProcessor,
    )

    torch.manual_seed(0)
    folder.mkdir(parents=True)
    # GroundingDINO splits the text into phrases at the bert-base-uncased ids of [CLS] (101),
    # [SEP] (102), "." (1012) and "?" (1029), so the tiny vocabulary keeps those ids.
    vocab = [f"[unused{i}]" for i in range(1030)]
    specials = {0: "[PAD]", 100: "[UNK]", 101: "[CLS]", 102: "[SEP]", 103: "[MASK]", 1012: ".", 1029: "?"}
    for i, t in specials.items():
        vocab[i] = t
    vocab[WORD_ID0:WORD_ID0 + len(WORDS)] = WORDS
    (folder / "vocab.txt").write_text("\n".join(vocab) + "\n")
    tok = BertTokenizer(str(folder / "vocab.txt"), model_max_length=32)
    cfg = GroundingDinoConfig(
        backbone_config={"model_type": "swin", "image_size": 64, "patch_size": 4, "embed_dim": 8,
                         "depths": [1, 1, 1, 1], "num_heads": [1, 1, 2, 2], "window_size": 2,
                         "out_indices": [2, 3, 4]},
        text_config={"model_type": "bert", "vocab_size": len(vocab), "hidden_size": 32,
                     "num_hidden_layers": 1, "num_attention_heads": 2, "intermediate_size": 64,
                     "max_position_embeddings": 32},
        d_model=32, encoder_layers=1, decoder_layers=2, encoder_ffn_dim=32, decoder_ffn_dim=32,
        encoder_attention_heads=2, decoder_attention_heads=2, encoder_n_points=2, decoder_n_points=2,
        num_queries=20, max_text_len=32,
    )
    GroundingDinoForObjectDetection(cfg).save_pretrained(folder)
    images = GroundingDinoImageProcessorPil(size={"shortest_edge": 64, "longest_edge": 96})
    GroundingDinoProcessor(image_processor=images, tokenizer=tok).save_pretrained(folder)
    return folder


def _save_florence2(folder: Path) -> Path:
    import torch
    from transformers import (
        BartTokenizer,
        CLIPImageProcessorPil,
        Florence2Config,
        Florence2ForConditionalGeneration,
        Florence2Processor,
    )
    from transformers.convert_slow_tokenizer import bytes_to_unicode

    torch.manual_seed(0)
    folder.mkdir(parents=True)
    # Byte-level BPE: every byte is a token (so any text encodes), plus merges for two words.
    words = ["<s>", "<pad>", "</s>", "<unk>", *sorted(set(bytes_to_unicode().values())),
             "mu", "mug", "Ġmug", "pl", "pla", "plat", "plate", "Ġplate"]
    (folder / "vocab.json").write_text(json.dumps({w: i for i, w in enumerate(words)}))
    merges = ["m u", "mu g", "Ġ mug", "p l", "pl a", "pla t", "plat e", "Ġ plate"]
    (folder / "merges.txt").write_text("\n".join(["#version: 0.2", *merges]) + "\n")
    tok = BartTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"), model_max_length=64,
                        extra_special_tokens={"image_token": "<image>"})
    tok.add_tokens(["<od>", "</od>", *[f"<loc_{i}>" for i in range(1000)]], special_tokens=True)
    # (320 decoder positions: the detector generates up to 256 tokens.)
    text = {"model_type": "bart", "vocab_size": len(tok), "d_model": 32, "encoder_layers": 1,
            "decoder_layers": 1, "encoder_attention_heads": 2, "decoder_attention_heads": 2,
            "encoder_ffn_dim": 64, "decoder_ffn_dim": 64, "max_position_embeddings": 320,
            "pad_token_id": tok.pad_token_id, "bos_token_id": tok.bos_token_id,
            "eos_token_id": tok.eos_token_id, "decoder_start_token_id": tok.eos_token_id,
            "forced_eos_token_id": tok.eos_token_id}
    vision = {"depths": [1, 1, 1, 1], "embed_dim": [8, 16, 32, 32], "num_heads": [1, 1, 2, 2],
              "num_groups": [1, 1, 2, 2], "window_size": 2, "projection_dim": 32,
              "max_position_embeddings": 8}
    cfg = Florence2Config(text_config=text, vision_config=vision, image_token_id=tok.image_token_id)
    Florence2ForConditionalGeneration(cfg).save_pretrained(folder)
    images = CLIPImageProcessorPil(size={"height": 64, "width": 64}, do_center_crop=False,
                                   crop_size={"height": 64, "width": 64})
    images.image_seq_length = (64 // 32) ** 2 + 1  # the vision tower's stride is 32, plus one pooled token
    tasks = ("ocr", "phrase_grounding", "pure_text", "description_with_bboxes", "description_with_polygons",
             "polygons", "bboxes", "description_with_bboxes_or_polygons")
    Florence2Processor(image_processor=images, tokenizer=tok,
                       post_processor_config={t: {} for t in tasks}).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    pytest.importorskip("transformers")
    root = tmp_path_factory.mktemp("det-models")
    return {"gdino": str(_save_grounding_dino(root / "gdino")), "florence": str(_save_florence2(root / "florence")),
            "sam": str(_save_sam(root / "sam"))}


def _photo() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)


def _one_line_error(output: str) -> str:
    lines = [ln for ln in output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in output, output
    return lines[0]


def test_grounding_dino_phrase_spans(models: dict[str, str]) -> None:
    from transformers import AutoProcessor

    tok = AutoProcessor.from_pretrained(models["gdino"]).tokenizer
    ids = tok("coffee mug. plate.").input_ids  # [CLS] coffee mug . plate . [SEP]
    assert _phrase_spans(ids, tok, 2) == [(1, 3), (4, 5)]
    assert _phrase_spans(ids, tok, 3) is None  # a truncated text: the phrases cannot be matched


def test_grounding_dino_sam(models: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    # Zero thresholds: every one of the 20 queries is a box, each named by its best prompt.
    opts = SegmentModelOptions(detector=models["gdino"], segmenter=models["sam"], prompt=("coffee mug", "plate"),
                               box_threshold=0.0, text_threshold=0.0, max_objects=6, min_area_px=1)
    dets, kind = detect_boxes(_photo(), opts)
    assert kind == "grounding-dino" and dets
    # The processor's own labels run prompts together ("coffee mug. plate. [SEP]"); ours are one prompt each.
    assert {d.label for d in dets} <= {"coffee mug", "plate"}
    for d in dets:
        x0, y0, x1, y1 = d.box
        assert 0 <= x0 < x1 <= W and 0 <= y0 < y1 <= H
    assert [d.score for d in dets] == sorted((d.score for d in dets), reverse=True)

    res = segment_photo(_photo(), opts)
    assert res.backend == "grounding-dino+sam"
    assert res.masks.shape == (H, W) and res.masks.dtype == np.uint16
    ids = {int(i) for i in np.unique(res.masks) if i}
    assert ids and ids == set(res.labels) == set(res.scores)
    assert set(res.labels.values()) <= {"coffee mug", "plate"}
    assert res.record()["segment_weights"] == {"detector": models["gdino"], "segmenter": models["sam"]}

    # No prompt token can reach a text threshold above 1: no box is named, a one-line error.
    strict = SegmentModelOptions(detector=models["gdino"], segmenter=models["sam"], prompt=("mug",),
                                 box_threshold=0.0, text_threshold=1.1)
    with pytest.raises(BackendError, match="found nothing") as e:
        segment_photo(_photo(), strict)
    assert "\n" not in str(e.value)
    with pytest.raises(BackendError, match="--prompt"):
        segment_photo(_photo(), SegmentModelOptions(detector=models["gdino"], segmenter=models["sam"]))


def _script_generate(monkeypatch: pytest.MonkeyPatch, answer: str) -> list[dict]:
    """Make Florence-2's ``generate`` run for real on the processor's inputs, then answer
    ``answer`` (what a trained model would have generated). Returns the recorded calls."""
    import torch
    from transformers import Florence2ForConditionalGeneration

    real = Florence2ForConditionalGeneration.generate
    calls: list[dict] = []

    def generate(self, **kwargs):
        out = real(self, **kwargs)
        calls.append({"inputs": {k: tuple(v.shape) for k, v in kwargs.items() if hasattr(v, "shape")},
                      "image_tokens": int((kwargs["input_ids"] == self.config.image_token_id).sum()),
                      "generated": tuple(out.shape)})
        from transformers import AutoTokenizer

        tok = AutoTokenizer.from_pretrained(self.name_or_path)
        return torch.tensor([tok(answer, add_special_tokens=False).input_ids])

    monkeypatch.setattr(Florence2ForConditionalGeneration, "generate", generate)
    return calls


def _loc(v: float, size: int) -> int:
    return min(int(v / (size / 1000)), 999)  # Florence-2 quantises coordinates into 1000 bins


def _answer(boxes: list[tuple[str, tuple[float, float, float, float]]], w: int, h: int,
            before: str = "", after: str = "") -> str:
    """Florence-2's ``<OD>`` answer naming ``boxes`` (pixels) in an image of ``w`` x ``h``."""
    runs = "".join(label + "".join(f"<loc_{_loc(c, s)}>" for c, s in zip(box, (w, h, w, h)))
                   for label, box in boxes)
    return f"</s><s>{before}{runs}{after}</s>"


def test_florence2_random_weights(models: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    opts = SegmentModelOptions(detector=models["florence"], segmenter=models["sam"], min_area_px=1)
    # The seeded random decoder repeats one <loc_k> token: every parsed box has zero size.
    try:
        res = segment_photo(_photo(), opts)
    except BackendError as e:
        assert "the florence2 detector found no objects" in str(e) and "\n" not in str(e), e
        return
    assert res.backend == "florence2+sam" and set(res.labels) == {int(i) for i in np.unique(res.masks) if i}
    assert all("loc_" not in v and "<" not in v for v in res.labels.values())


def test_florence2_parsing(models: dict[str, str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    truth = [("mug", (4.0, 6.0, 30.0, 40.0)), ("plate", (20.0, 10.0, 60.0, 44.0))]
    # A trained model's answer, plus the junk a malformed one contains: a box with no label
    # text but a leading location token (which the processor's parser takes as the label),
    # and a zero-size box.
    lead, tiny = "<loc_5><loc_100><loc_200><loc_600><loc_700>", "book<loc_10><loc_10><loc_10><loc_10>"
    calls = _script_generate(monkeypatch, _answer(truth, W, H, lead, tiny))
    dets, kind = detect_boxes(_photo(), SegmentModelOptions(detector=models["florence"], segmenter=models["sam"]))
    assert kind == "florence2" and len(calls) == 1
    # The processor put one <image> token per visual token (2 x 2 patches + 1) and the real generate ran.
    assert calls[0]["image_tokens"] == 5 and calls[0]["inputs"]["pixel_values"] == (1, 3, 64, 64)
    assert [d.label for d in dets] == ["object", "mug", "plate"]  # not "loc_5>"; "book" has no area
    assert np.allclose(dets[0].box, (6, 9, 38, 33), atol=1)
    for d, (_, box) in zip(dets[1:], truth):
        assert np.allclose(d.box, box, atol=W / 1000 + 1), (d.box, box)  # one bin and integer rounding
    assert all(d.score == 1.0 for d in dets)

    # With prompts, only boxes whose label is asked for are kept.
    calls = _script_generate(monkeypatch, _answer(truth, W, H))
    opts = SegmentModelOptions(detector=models["florence"], segmenter=models["sam"], prompt=("Plate",), min_area_px=1)
    dets, _ = detect_boxes(_photo(), opts)
    assert [d.label for d in dets] == ["plate"]
    res = segment_photo(_photo(), opts)
    assert res.backend == "florence2+sam" and set(res.labels.values()) <= {"plate"}
    assert set(res.labels) == {int(i) for i in np.unique(res.masks) if i}
    ys, xs = np.nonzero(res.masks)  # SAM's mask, cut to the box (x 20-60, y 10-44) and a 10 % margin
    assert xs.min() >= 20 - 4 - 1 and xs.max() < 60 + 4 + 1 and ys.min() >= 10 - 3.4 - 1 and ys.max() < 44 + 3.4 + 1


def _boxes_of(masks_png: Path, labels_json: Path) -> list[tuple[str, tuple[float, float, float, float]]]:
    masks = np.asarray(Image.open(masks_png))
    out = []
    for k, label in json.loads(labels_json.read_text()).items():
        ys, xs = np.nonzero(masks == int(k))
        out.append((label, (float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1))))
    return out


def test_florence2_through_export(small: Path, models: dict[str, str], tmp_path: Path,  # noqa: F811
                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    w, h = Image.open(small / "rgb.png").size
    truth = _boxes_of(small / "masks.png", small / "labels.json")
    calls = _script_generate(monkeypatch, _answer(truth, w, h))
    out = tmp_path / "out"
    res = runner.invoke(app, ["export", *_base(small), "--depth", str(small / "depth.png"),
                              "--segment-model", models["florence"], "--segment-masks", models["sam"],
                              "-o", str(out), *FAST])  # Florence-2 <OD> needs no --prompt
    assert "segmenting the photo with the open-vocabulary model" in res.output, res.output
    assert len(calls) == 1
    assert res.exit_code == 0, res.output
    doc = _scene_json(out)
    assert doc["inputs"]["masks_source"] == "model"
    assert doc["inputs"]["segment_backend"] == "florence2+sam"
    assert doc["inputs"]["segment_weights"] == {"detector": str(Path(models["florence"]).resolve()),
                                                "segmenter": str(Path(models["sam"]).resolve())}
    assert sorted(o["label"] for o in doc["objects"]) == sorted(label for label, _ in truth)


def _script_boxes(monkeypatch: pytest.MonkeyPatch, truth: list[tuple[str, tuple[float, float, float, float]]],
                  w: int, h: int) -> list[int]:
    """Make GroundingDINO's forward run for real, then overwrite its first queries with
    ``truth`` (pixel boxes, each scoring high on its own label's token only) and push the other
    queries below any threshold: what a trained model would answer. Returns the call count."""
    import torch
    from transformers import GroundingDinoForObjectDetection

    real = GroundingDinoForObjectDetection.forward
    calls: list[int] = []

    def forward(self, *args, **kwargs):
        out = real(self, *args, **kwargs)
        ids = kwargs["input_ids"][0]
        logits = torch.where(torch.isinf(out.logits), out.logits, torch.full_like(out.logits, -10.0))
        boxes = out.pred_boxes.clone()
        for q, (label, (x0, y0, x1, y1)) in enumerate(truth):
            boxes[0, q] = torch.tensor([(x0 + x1) / 2 / w, (y0 + y1) / 2 / h, (x1 - x0) / w, (y1 - y0) / h])
            logits[0, q, : len(ids)][ids == WORD_ID0 + WORDS.index(label)] = 5.0
        out.logits, out.pred_boxes = logits, boxes
        calls.append(len(ids))
        return out

    monkeypatch.setattr(GroundingDinoForObjectDetection, "forward", forward)
    return calls


def test_grounding_dino_through_export(small: Path, models: dict[str, str], tmp_path: Path,  # noqa: F811
                                       monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    args = [*_base(small), "--depth", str(small / "depth.png"), "--segment-model", models["gdino"],
            "--segment-masks", models["sam"], *FAST]
    # The random model's own boxes are a few pixels wide: at best a tiny object, at worst one error line.
    res = runner.invoke(app, ["export", *args, "--prompt", "mug, plate", "--box-threshold", "0.01",
                              "-o", str(tmp_path / "random")])
    assert "segmenting the photo with the open-vocabulary model" in res.output, res.output
    if res.exit_code == 2:
        _one_line_error(res.output)
        assert not (tmp_path / "random").exists()
    else:
        assert res.exit_code == 0, res.output
        assert {o["label"] for o in _scene_json(tmp_path / "random")["objects"]} <= {"mug", "plate"}

    # A trained model's answer: the example's boxes, each named by its own prompt's token.
    w, h = Image.open(small / "rgb.png").size
    truth = _boxes_of(small / "masks.png", small / "labels.json")
    calls = _script_boxes(monkeypatch, truth, w, h)
    photo = np.asarray(Image.open(small / "rgb.png").convert("RGB"))
    dets, _ = detect_boxes(photo, SegmentModelOptions(detector=models["gdino"], segmenter=models["sam"],
                                                      prompt=("bowl", "mug", "plate", "book")))
    # The label is the prompt whose token the box scores on, whatever its position in the text.
    assert [d.label for d in dets] == [label for label, _ in truth]
    for d, (_, box) in zip(dets, truth):
        assert np.allclose(d.box, box, atol=1e-3)
    out = tmp_path / "out"
    res = runner.invoke(app, ["export", *args, "--prompt", "bowl, mug, plate, book", "-o", str(out)])
    assert calls == [10, 10]  # [CLS] bowl . mug . plate . book . [SEP], for detect_boxes and export
    assert res.exit_code == 0, res.output
    doc = _scene_json(out)
    assert doc["inputs"]["masks_source"] == "model"
    assert doc["inputs"]["segment_backend"] == "grounding-dino+sam"
    assert doc["inputs"]["segment_weights"] == {"detector": str(Path(models["gdino"]).resolve()),
                                                "segmenter": str(Path(models["sam"]).resolve())}
    # Every box is an object unless the merge of overlapping masks (random SAM masks fill their
    # boxes, and the mug's box lies on the plate's) or reconstruction took it, which is reported.
    merged = [wn for wn in doc["warnings"] if wn.startswith("segmentation:")]
    n_merged = int(merged[0].split()[1]) if merged else 0
    assert len(doc["objects"]) == len(truth) - n_merged
    assert {o["label"] for o in doc["objects"]} <= {label for label, _ in truth}
