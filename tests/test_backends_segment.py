"""Open-vocabulary segmentation with tiny random-weight OWLv2 + SAM saved and loaded offline."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from cast_sim.backends.segment import (
    Detection,
    SegmentModelOptions,
    label_image,
    merge_detections,
    segment_photo,
)
from cast_sim.errors import BackendError

H, W = 48, 64


def _save_owlv2(folder: Path) -> Path:
    import torch
    from transformers import (
        CLIPTokenizer,
        Owlv2Config,
        Owlv2ForObjectDetection,
        Owlv2ImageProcessor,
        Owlv2Processor,
    )

    torch.manual_seed(0)
    folder.mkdir(parents=True)
    # Id 0 is reserved: OWL treats a query whose first token is 0 as padding.
    words = ["!", "<|startoftext|>", "<|endoftext|>", "mug</w>", "plate</w>", "book</w>"]
    (folder / "vocab.json").write_text(json.dumps({w: i for i, w in enumerate(words)}))
    (folder / "merges.txt").write_text("#version: 0.2\n")
    tok = CLIPTokenizer(str(folder / "vocab.json"), str(folder / "merges.txt"),
                        pad_token="!", model_max_length=8)
    text = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                vocab_size=len(words), max_position_embeddings=8, bos_token_id=1, eos_token_id=2,
                pad_token_id=0)
    vision = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                  image_size=64, patch_size=16)
    Owlv2ForObjectDetection(Owlv2Config(text_config=text, vision_config=vision, projection_dim=32)).save_pretrained(folder)
    Owlv2Processor(image_processor=Owlv2ImageProcessor(size={"height": 64, "width": 64}),
                   tokenizer=tok).save_pretrained(folder)
    return folder


def _save_sam(folder: Path) -> Path:
    import torch
    from transformers import SamConfig, SamImageProcessor, SamModel, SamProcessor

    torch.manual_seed(0)
    cfg = SamConfig(
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                           image_size=64, patch_size=16, output_channels=16, global_attn_indexes=[1],
                           window_size=2, mlp_dim=64, num_pos_feats=8),
        prompt_encoder_config=dict(hidden_size=16, image_size=64, patch_size=16, mask_input_channels=4),
        mask_decoder_config=dict(hidden_size=16, mlp_dim=32, num_hidden_layers=2, num_attention_heads=2,
                                 iou_head_hidden_dim=16),
        initializer_range=0.02,  # the default 1e-10 makes CPU maths denormal-slow
    )
    SamModel(cfg).save_pretrained(folder)
    SamProcessor(image_processor=SamImageProcessor(
        size={"longest_edge": 64}, pad_size={"height": 64, "width": 64},
        mask_size={"longest_edge": 16}, mask_pad_size={"height": 16, "width": 16})).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, str]:
    pytest.importorskip("transformers")
    root = tmp_path_factory.mktemp("seg-models")
    return str(_save_owlv2(root / "owlv2")), str(_save_sam(root / "sam"))


def test_owlv2_sam_end_to_end(models: tuple[str, str], monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    photo = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    # Random weights give random boxes: a zero threshold guarantees detections.
    opts = SegmentModelOptions(detector=models[0], segmenter=models[1], prompt=("mug", "plate"),
                               box_threshold=0.0, max_objects=6, min_area_px=1)
    res = segment_photo(photo, opts)
    assert res.masks.shape == (H, W) and res.masks.dtype == np.uint16
    ids = {int(i) for i in np.unique(res.masks) if i}
    assert ids and ids == set(res.labels) == set(res.scores)
    assert set(res.labels.values()) <= {"mug", "plate"}
    assert res.backend == "owlv2+sam"
    assert res.record()["segment_weights"] == {"detector": models[0], "segmenter": models[1]}


def test_prompt_required_and_bad_weights(models: tuple[str, str], tmp_path: Path,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    photo = np.zeros((H, W, 3), np.uint8)
    with pytest.raises(BackendError, match="--prompt"):
        segment_photo(photo, SegmentModelOptions(detector=models[0], segmenter=models[1]))
    with pytest.raises(BackendError, match="cannot load the detector"):
        segment_photo(photo, SegmentModelOptions(detector=str(tmp_path), segmenter=models[1], prompt=("mug",)))
    with pytest.raises(BackendError, match="expected one of"):
        segment_photo(photo, SegmentModelOptions(detector=models[1], segmenter=models[1], prompt=("mug",)))


def _rect(y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[y0:y1, x0:x1] = True
    return m


def test_merge_overlapping_detections() -> None:
    box = (0.0, 0.0, 1.0, 1.0)
    mug_a = Detection(box, 0.9, "mug", _rect(10, 30, 10, 30))
    mug_b = Detection(box, 0.5, "cup", _rect(11, 31, 10, 30))  # same object, another prompt
    handle = Detection(box, 0.4, "mug", _rect(12, 20, 12, 20))  # box inside the mug
    plate = Detection(box, 0.8, "plate", _rect(25, 45, 0, 60))  # overlaps the mug a little
    speck = Detection(box, 0.95, "plate", _rect(0, 2, 0, 2))
    kept, notes = merge_detections([mug_b, plate, handle, mug_a, speck], merge_iou=0.6, min_area_px=10)
    assert [d.label for d in kept] == ["mug", "plate"]
    assert kept[0].score == 0.9 and kept[0].mask.sum() == 21 * 20  # union of both mug masks
    assert len(notes) == 3
    masks = label_image(kept, (H, W))
    # Where mug and plate overlap the smaller mask (the mug, in front) keeps its pixels.
    assert masks[27, 15] == 1 and masks[40, 5] == 2 and masks[0, 0] == 0
