"""Open-vocabulary instance segmentation: text-prompted boxes, then box-prompted masks.

Boxes come from OWLv2 / OWL-ViT or GroundingDINO (text prompts) or Florence-2's
``<OD>`` task (no prompt); masks from SAM or SAM2 prompted with those boxes (all
through transformers, weights from a folder or the Hugging Face cache). Duplicate
detections of one object (two prompts matching the same mug, a box inside a box)
are merged by mask IoU / containment, keeping the higher-scoring label.
"""

from __future__ import annotations

import inspect
import logging
import re
from dataclasses import dataclass, field

import numpy as np

from cast_sim.backends import require
from cast_sim.backends.options import SegmentModelOptions
from cast_sim.errors import BackendError

log = logging.getLogger(__name__)

DETECTOR_TYPES = ("owlv2", "owlvit", "grounding-dino", "florence2")
SEGMENTER_TYPES = ("sam", "sam2")


@dataclass(frozen=True)
class Detection:
    """One detected object.

    Attributes:
        box: ``(x0, y0, x1, y1)`` in pixels.
        score: Detector confidence.
        label: The prompt (or Florence-2 label) that matched.
        mask: H x W bool, None before segmentation.
    """

    box: tuple[float, float, float, float]
    score: float
    label: str
    mask: np.ndarray | None = None


@dataclass(frozen=True)
class SegmentResult:
    """Instance masks from the learned segmentation.

    Attributes:
        masks: H x W uint16, 0 = background, k = object k.
        labels: ``{k: label}`` for every id in ``masks``.
        scores: ``{k: detector score}``.
        backend: ``<detector type>+<segmenter type>``.
        weights: ``{"detector": ..., "segmenter": ...}``.
        warnings: What was dropped or merged.
    """

    masks: np.ndarray
    labels: dict[int, str]
    scores: dict[int, float]
    backend: str
    weights: dict[str, str]
    warnings: list[str] = field(default_factory=list)

    def record(self) -> dict[str, object]:
        """What to store in ``scene.json`` ``inputs``."""
        return {"masks_source": "model", "segment_backend": self.backend, "segment_weights": self.weights}


def _device(name: str) -> str:
    if name != "auto":
        return name
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def _load(model: str, auto_model: str, what: str, allowed: tuple[str, ...]) -> tuple[object, object, str]:
    transformers = require("transformers", what)
    try:
        config = transformers.AutoConfig.from_pretrained(model)
        if config.model_type not in allowed:
            raise BackendError(
                f"{what} {model!r} is a {config.model_type!r} model; expected one of {', '.join(allowed)}"
            )
        processor = transformers.AutoProcessor.from_pretrained(model)
        if config.model_type == "florence2":
            net = transformers.AutoModelForImageTextToText.from_pretrained(model)
        else:
            net = getattr(transformers, auto_model).from_pretrained(model)
    except (OSError, ValueError) as e:
        raise BackendError(f"cannot load the {what} {model!r}: {e}") from None
    return processor, net, config.model_type


# Florence-2's parser takes any text before four <loc_k> tokens as the label; on malformed
# output that text is a piece of a location token or a task tag.
_FLORENCE_JUNK = re.compile(r"</?[A-Za-z_]+>|<?loc_\d+>?")


def _florence_od(processor: object, net: object, image: object, device: str,
                 prompts: list[str]) -> list[Detection]:
    """Florence-2 ``<OD>``: generated ``label<loc_x0><loc_y0><loc_x1><loc_y1>`` runs as boxes.

    Florence-2 gives no scores (every box scores 1); with prompts, only boxes whose label
    is one of them are kept.
    """
    inputs = processor(text="<OD>", images=image, return_tensors="pt").to(device)
    ids = net.generate(**inputs, max_new_tokens=256, num_beams=1, do_sample=False)
    text = processor.batch_decode(ids, skip_special_tokens=False)[0]
    try:
        parsed = processor.post_process_generation(text, task="<OD>", image_size=image.size)["<OD>"]
    except ValueError as e:  # a processor saved without its post_processor_config
        raise BackendError(f"cannot parse the Florence-2 answer: {e}") from None
    wanted = {p.lower() for p in prompts}
    dets = []
    for box, label in zip(parsed.get("bboxes", []), parsed.get("labels", [])):
        label = " ".join(_FLORENCE_JUNK.sub(" ", str(label)).split()) or "object"
        if not wanted or label.lower() in wanted:
            dets.append(Detection(tuple(float(b) for b in box), 1.0, label))
    return dets


def _phrase_spans(input_ids: list[int], tokenizer: object, n: int) -> list[tuple[int, int]] | None:
    """Token positions ``[start, end)`` of each of the ``n`` phrases in GroundingDINO's
    ``"a. b."`` text (phrases end at ``.``; ``[CLS]``/``[SEP]`` bound the text), or None
    when they cannot be told apart (text truncated)."""
    delims = {tokenizer.cls_token_id, tokenizer.sep_token_id, *tokenizer.convert_tokens_to_ids([".", "?"])}
    spans, start = [], None
    for i, t in enumerate(input_ids):
        if t in delims:
            if start is not None and i > start:
                spans.append((start, i))
            start = i + 1
    return spans if len(spans) == n else None


def _grounding_dino(processor: object, net: object, image: object, device: str, prompts: list[str],
                    options: SegmentModelOptions) -> list[Detection]:
    """GroundingDINO boxes, each labelled with the prompt whose tokens it scores highest.

    The processor's own text labels are the decoded tokens above ``text_threshold``, which
    can run several prompts together (``"mug plate"``) or be empty; the label here is always
    one prompt, and a box none of whose prompt tokens reaches ``text_threshold`` is dropped.
    """
    names = [" ".join(p.lower().replace(".", " ").replace("?", " ").split()) for p in prompts]
    w, h = image.size
    inputs = processor(images=image, text=". ".join(names) + ".", return_tensors="pt").to(device)
    out = net(**inputs)
    res = processor.post_process_grounded_object_detection(
        out, inputs["input_ids"], threshold=options.box_threshold,
        text_threshold=options.text_threshold, target_sizes=[(h, w)])[0]
    probs = out.logits[0].sigmoid()
    probs = probs[probs.max(-1).values > options.box_threshold]  # the rows post-processing kept, in order
    ids = inputs["input_ids"][0].tolist()
    spans = _phrase_spans(ids, processor.tokenizer, len(names))
    dets = []
    texts = res["text_labels"] if "text_labels" in res else res["labels"]  # (text_labels: transformers >= 4.51)
    for box, score, p, text in zip(res["boxes"].tolist(), res["scores"].tolist(), probs, texts):
        if spans is not None:
            per = [float(p[a:b].max()) if a < len(p) else 0.0 for a, b in spans]
            k = int(np.argmax(per))
            if per[k] < options.text_threshold:
                continue
        else:  # fall back to the first prompt named in the decoded label
            found = [k for k, n in enumerate(names) if n and n in str(text)]
            if not found:
                continue
            k = found[0]
        dets.append(Detection(tuple(box), float(score), prompts[k]))
    if res["boxes"].shape[0] and not dets:
        log.info("grounding-dino: %d boxes, none named by a prompt above text_threshold=%g",
                 res["boxes"].shape[0], options.text_threshold)
    return dets


def detect_boxes(photo: np.ndarray, options: SegmentModelOptions) -> tuple[list[Detection], str]:
    """Boxes for the prompts in ``photo`` (scores above ``box_threshold``, best first).

    Returns:
        ``(detections, detector model_type)``.
    """
    torch = require("torch", "open-vocabulary segmentation")
    from PIL import Image

    processor, net, kind = _load(options.detector, "AutoModelForZeroShotObjectDetection", "detector",
                                 DETECTOR_TYPES)
    prompts = [p.strip() for p in options.prompt if p.strip()]
    if kind != "florence2" and not prompts:
        raise BackendError(f"the {kind} detector needs --prompt (object names, comma separated)")
    device = _device(options.device)
    net = net.to(device).eval()
    image = Image.fromarray(photo[..., :3])
    h, w = photo.shape[:2]
    dets: list[Detection] = []
    with torch.no_grad():
        if kind == "florence2":
            dets = _florence_od(processor, net, image, device, prompts)
        elif kind == "grounding-dino":
            dets = _grounding_dino(processor, net, image, device, prompts, options)
        else:
            inputs = processor(text=[prompts], images=image, return_tensors="pt").to(device)
            out = net(**inputs)
            # (OWLv2 pads to a square; its post-processing undoes that given the true size.)
            res = processor.post_process_grounded_object_detection(
                out, threshold=options.box_threshold, target_sizes=[(h, w)])[0]
            for box, score, k in zip(res["boxes"].tolist(), res["scores"].tolist(), res["labels"].tolist()):
                dets.append(Detection(tuple(box), float(score), prompts[int(k)]))
    clipped = []
    for d in dets:
        x0, y0, x1, y1 = d.box
        x0, x1 = sorted((min(max(x0, 0.0), w), min(max(x1, 0.0), w)))
        y0, y1 = sorted((min(max(y0, 0.0), h), min(max(y1, 0.0), h)))
        if x1 - x0 >= 1 and y1 - y0 >= 1:
            clipped.append(Detection((x0, y0, x1, y1), d.score, d.label))
    clipped.sort(key=lambda d: -d.score)
    return clipped[: options.max_objects], kind


def masks_from_boxes(photo: np.ndarray, detections: list[Detection], options: SegmentModelOptions) -> tuple[list[Detection], str]:
    """Segment each detection's box with SAM / SAM2.

    Returns:
        ``(detections with masks, segmenter model_type)``.
    """
    torch = require("torch", "open-vocabulary segmentation")
    from PIL import Image

    processor, net, kind = _load(options.segmenter, "AutoModel", "segmenter", SEGMENTER_TYPES)
    if not detections:
        return [], kind
    device = _device(options.device)
    net = net.to(device).eval()
    boxes = [[list(d.box) for d in detections]]
    inputs = processor(images=Image.fromarray(photo[..., :3]), input_boxes=boxes, return_tensors="pt").to(device)
    model_inputs = {k: v for k, v in inputs.items() if k in ("pixel_values", "input_boxes")}
    with torch.no_grad():
        out = net(**model_inputs, multimask_output=False)
    post = getattr(processor, "post_process_masks", None) or processor.image_processor.post_process_masks
    args = [out.pred_masks.cpu(), inputs["original_sizes"].cpu()]
    if "reshaped_input_sizes" in inspect.signature(post).parameters or kind == "sam":
        args.append(inputs["reshaped_input_sizes"].cpu())
    masks = post(*args)[0]  # n x 1 x H x W bool
    masks = masks.reshape(len(detections), -1, *photo.shape[:2])[:, 0].numpy().astype(bool)
    if options.box_margin >= 0:
        masks = np.stack([m & _box_window(d.box, options.box_margin, m.shape) for d, m in zip(detections, masks)])
    return [Detection(d.box, d.score, d.label, m) for d, m in zip(detections, masks)], kind


def _box_window(box: tuple[float, float, float, float], margin: float, shape: tuple[int, int]) -> np.ndarray:
    """H x W bool: ``box`` grown by ``margin`` of its width / height on every side."""
    x0, y0, x1, y1 = box
    mx, my = margin * (x1 - x0), margin * (y1 - y0)
    out = np.zeros(shape, bool)
    out[max(int(np.floor(y0 - my)), 0):int(np.ceil(y1 + my)), max(int(np.floor(x0 - mx)), 0):int(np.ceil(x1 + mx))] = True
    return out


def merge_detections(detections: list[Detection], merge_iou: float, min_area_px: int = 0) -> tuple[list[Detection], list[str]]:
    """Mask non-maximum suppression.

    Detections are visited by decreasing score; one whose mask overlaps an already kept
    mask by IoU above ``merge_iou``, or lies mostly (``merge_iou`` of its area) inside it,
    is the same object: its pixels join the kept mask and its label is dropped.

    Returns:
        ``(kept detections, messages about what was merged or dropped)``.
    """
    kept: list[Detection] = []
    notes: list[str] = []
    for d in sorted(detections, key=lambda d: -d.score):
        m = d.mask
        area = int(m.sum()) if m is not None else 0
        if area < max(1, min_area_px):
            notes.append(f"dropped a {d.label!r} detection: mask of {area} px")
            continue
        for i, k in enumerate(kept):
            inter = int(np.logical_and(m, k.mask).sum())
            union = int(np.logical_or(m, k.mask).sum())
            small = min(area, int(k.mask.sum()))
            if inter / union > merge_iou or inter / small > merge_iou:
                kept[i] = Detection(k.box, k.score, k.label, np.logical_or(k.mask, m))
                notes.append(f"merged a {d.label!r} detection ({d.score:.2f}) into {k.label!r} ({k.score:.2f})")
                break
        else:
            kept.append(d)
    return kept, notes


def label_image(detections: list[Detection], shape: tuple[int, int]) -> np.ndarray:
    """H x W uint16 ids 1..n in the order of ``detections``; where masks still overlap
    the smaller one wins (it is usually the object in front, a mug on a plate)."""
    out = np.zeros(shape, np.uint16)
    order = sorted(range(len(detections)), key=lambda i: -int(detections[i].mask.sum()))
    for i in order:
        out[detections[i].mask] = i + 1
    return out


def segment_photo(photo: np.ndarray, options: SegmentModelOptions) -> SegmentResult:
    """Open-vocabulary instance masks and labels of ``photo``.

    Raises:
        BackendError: transformers missing, weights not loadable, no prompt for a
            prompted detector, or nothing detected.
    """
    warnings: list[str] = []
    dets, det_kind = detect_boxes(photo, options)
    if not dets and det_kind == "florence2":
        raise BackendError(
            f"the florence2 detector found no objects{' named ' + ', '.join(options.prompt) if options.prompt else ''}"
            " (its <OD> answer held no box of at least 1 x 1 px)"
        )
    if not dets:
        raise BackendError(
            f"the {det_kind} detector found nothing above box_threshold={options.box_threshold:g} "
            f"for prompts {list(options.prompt)}; lower the threshold or change the prompt"
        )
    dets, seg_kind = masks_from_boxes(photo, dets, options)
    kept, notes = merge_detections(dets, options.merge_iou, options.min_area_px)
    for n in notes:
        log.info(n)
    if len(kept) < len(dets):
        warnings.append(f"segmentation: {len(dets) - len(kept)} of {len(dets)} detections merged or dropped")
    masks = label_image(kept, photo.shape[:2])
    present = {int(i) for i in np.unique(masks) if i}
    labels = {i + 1: d.label for i, d in enumerate(kept) if i + 1 in present}
    scores = {i + 1: d.score for i, d in enumerate(kept) if i + 1 in present}
    if not labels:
        raise BackendError("segmentation: every detection's mask was empty or too small")
    return SegmentResult(masks, labels, scores, f"{det_kind}+{seg_kind}",
                         {"detector": options.detector, "segmenter": options.segmenter}, warnings)
