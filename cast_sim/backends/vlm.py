"""Relation graph from a vision-language model (PAPER.md, "Scene relation graph").

The photo is shown with Set-of-Mark ids (:mod:`cast_sim.backends.som`) to any
OpenAI-compatible chat-completions endpoint, which is asked for every pair of
objects in contact and one of six fine relations. Several samples are drawn with
re-drawn colours and shuffled ids; a directed relation is kept when more than
half of the valid answers name it. Network failures never crash the pipeline:
they return no relations plus a warning, and the geometric graph stands.
"""

from __future__ import annotations

import base64
import io
import json
import logging
import os
import re
import urllib.error
import urllib.request
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from PIL import Image

from cast_sim.backends.som import draw_marks
from cast_sim.scene import Relation, Scene

log = logging.getLogger(__name__)

# Fine relation names as the model is asked to write them -> Relation.detail.
FINE_RELATIONS = {
    "Stack": "stack",
    "Lean": "lean",
    "Hang": "hang",
    "Clamped": "clamped",
    "Contained": "contained",
    "Edge/Point": "edge",
}

PROMPT = """\
The image shows a scene; every object carries a numeric mark drawn at its centre.
Marked objects: {objects}.

Find every pair of marked objects that physically touch, and for each pair say
which one of these six relations holds between object A (first id) and object B
(second id):
- Stack: A rests on top of B; B carries A from below.
- Lean: A leans against B; B holds A up from the side.
- Hang: A hangs from B; B holds A from above.
- Clamped: A is gripped by B from several sides.
- Contained: A is inside B.
- Edge/Point: A touches B only along an edge or at a point; neither really carries the other.
If a contact is ambiguous, answer Stack. Leave out pairs that do not touch.

Answer with only a JSON list, one element per touching pair, for example
[{{"pair": [3, 1], "relationship": "Stack", "reason": "the cup stands on the plate"}}].
Answer [] when no objects touch."""

RETRY_PROMPT = (
    "That answer could not be read as JSON. Reply again with only the JSON list of "
    '{"pair": [a, b], "relationship": ..., "reason": ...} objects, nothing else.'
)


@dataclass(frozen=True)
class VlmOptions:
    """How the VLM relation graph is queried."""

    url: str
    """Base URL of an OpenAI-compatible API (``.../v1``) or the full ``.../chat/completions`` URL."""
    model: str
    """Model name sent in the request."""
    samples: int = 5
    """Ensemble size: marked images with re-drawn colours and shuffled ids, one request each."""
    timeout_s: float = 30.0
    """Timeout of one HTTP request, seconds."""
    seed: int = 0
    """Seed of the mark colours and id shuffles."""
    api_key_env: str = "CAST_SIM_VLM_API_KEY"
    """Environment variable holding the API key (sent as a bearer token when set)."""
    temperature: float = 0.7
    """Sampling temperature; the ensemble relies on some sampling noise."""
    max_tokens: int = 1024
    """Upper bound on the answer length."""


class _Unreachable(Exception):
    """The endpoint failed (HTTP error, timeout, refused connection, not a chat answer)."""


def endpoint(url: str) -> str:
    """The chat-completions URL for ``url`` (kept as given when it already ends so)."""
    url = url.rstrip("/")
    return url if url.endswith("/chat/completions") else f"{url}/chat/completions"


def _data_url(image: np.ndarray) -> str:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _post(url: str, payload: dict[str, Any], api_key: str | None, timeout_s: float) -> str:
    headers = {"Content-Type": "application/json"}
    if api_key:
        headers["Authorization"] = f"Bearer {api_key}"
    req = urllib.request.Request(url, json.dumps(payload).encode(), headers, method="POST")
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as resp:
            body = resp.read()
    except urllib.error.HTTPError as e:
        raise _Unreachable(f"HTTP {e.code} {e.reason}") from None
    except (urllib.error.URLError, TimeoutError, ConnectionError) as e:
        reason = getattr(e, "reason", e)
        raise _Unreachable(f"no answer within {timeout_s:g} s ({reason})") from None
    try:
        doc = json.loads(body)
        content = doc["choices"][0]["message"]["content"]
    except (ValueError, KeyError, IndexError, TypeError):
        raise _Unreachable("the answer is not an OpenAI chat-completions response") from None
    if isinstance(content, list):  # some servers return content parts
        content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
    return str(content or "")


_FENCE = re.compile(r"```(?:json|JSON)?\s*(.*?)```", re.DOTALL)


def _json_values(text: str) -> Iterator[Any]:
    """Every JSON value that starts at a ``[`` or ``{`` of the answer, fenced blocks first."""
    decoder = json.JSONDecoder()
    for cand in [m.group(1) for m in _FENCE.finditer(text)] + [text]:
        for start in [i for i, ch in enumerate(cand) if ch in "[{"]:
            try:
                yield decoder.raw_decode(cand, start)[0]
            except ValueError:
                continue


def parse_answer(text: str) -> list[dict[str, Any]]:
    """The list of relation objects in a model's answer.

    Accepts a bare JSON list, one inside a code fence, one surrounded by prose, or an
    object wrapping the list (``{"relations": [...]}``).

    Raises:
        ValueError: No JSON list of objects can be found.
    """
    for value in _json_values(text):
        if isinstance(value, dict):
            lists = [v for v in value.values() if isinstance(v, list)]
            if "pair" in value:
                value = [value]
            elif len(lists) == 1:
                value = lists[0]
            else:
                continue
        if isinstance(value, list) and all(isinstance(v, dict) for v in value):
            return value
    raise ValueError(f"no JSON list of relations in the answer: {text[:120]!r}")


def _fine_relation(name: Any) -> str | None:
    key = re.sub(r"[^a-z]", "", str(name).lower())
    for fine, detail in FINE_RELATIONS.items():
        if key == re.sub(r"[^a-z]", "", fine.lower()):
            return detail
    return {"edge": "edge", "point": "edge", "stacked": "stack", "leaning": "lean", "hanging": "hang",
            "contain": "contained", "inside": "contained", "clamp": "clamped"}.get(key)


def _as_id(value: Any) -> int | None:
    m = re.fullmatch(r"\s*#?\s*(\d+)\s*", str(value))
    return int(m.group(1)) if m else None


def _directed_edges(items: list[dict[str, Any]], names_by_mark: dict[int, str], problems: list[str]) -> set[tuple[str, str, str]]:
    """``{(child, parent, detail)}`` of one answer (object A of a pair is the child)."""
    edges: set[tuple[str, str, str]] = set()
    for item in items:
        pair = item.get("pair")
        detail = _fine_relation(item.get("relationship", item.get("relation", "")))
        if not isinstance(pair, (list, tuple)) or len(pair) != 2:
            problems.append(f"skipped an entry without a two-id pair: {item!r:.80}")
            continue
        a, b = (_as_id(p) for p in pair)
        if a not in names_by_mark or b not in names_by_mark or a == b:
            problems.append(f"skipped pair {pair!r}: not two different marked ids")
            continue
        if detail is None:
            problems.append(
                f"skipped pair {pair!r}: relationship {item.get('relationship')!r} is not one of "
                f"{', '.join(FINE_RELATIONS)}"
            )
            continue
        edges.add((names_by_mark[a], names_by_mark[b], detail))
    return edges


def _relation(child: str, parent: str, detail: str) -> Relation:
    kind = "contact" if detail == "edge" else "support"
    return Relation(parent=parent, child=child, kind=kind, detail=detail, source="vlm")


def vote(answers: list[set[tuple[str, str, str]]]) -> tuple[Relation, ...]:
    """Majority vote over the directed edges of several answers.

    A directed edge (child, parent) is kept when more than half of the answers name
    it, with its most frequent fine relation. Edges kept in both directions, and
    Edge/Point contacts, become one ``contact`` (PAPER.md).
    """
    if not answers:
        return ()
    need = len(answers) / 2.0
    count: Counter[tuple[str, str]] = Counter()
    details: dict[tuple[str, str], Counter[str]] = {}
    for edges in answers:
        for child, parent, detail in edges:
            count[(child, parent)] += 1
            details.setdefault((child, parent), Counter())[detail] += 1
    kept = {e: details[e].most_common(1)[0][0] for e, n in count.items() if n > need}
    out: list[Relation] = []
    done: set[frozenset[str]] = set()
    for (child, parent), detail in sorted(kept.items()):
        key = frozenset((child, parent))
        if key in done:
            continue
        done.add(key)
        if (parent, child) in kept:
            out.append(Relation(parent=parent, child=child, kind="contact", detail="edge", source="vlm"))
        else:
            out.append(_relation(child, parent, detail))
    return tuple(out)


def vlm_relations(scene: Scene, options: VlmOptions) -> tuple[tuple[Relation, ...], list[str]]:
    """Ask a VLM for the scene's relation graph.

    Args:
        scene: A reconstructed scene with ``photo``, ``masks`` and objects.
        options: Endpoint, model and ensemble settings.

    Returns:
        ``(relations, warnings)``: relations with ``source="vlm"`` (empty when the
        endpoint failed or no answer could be read, with the reason in ``warnings``).
        Merge them with the geometric ones via
        :func:`cast_sim.correct.relations.merge_relations`.
    """
    warnings: list[str] = []

    def warn(msg: str) -> None:
        log.warning(msg)
        warnings.append(msg)

    if scene.photo is None or scene.masks is None:
        warn("VLM relations skipped: the scene has no photo or masks; using the geometric graph")
        return (), warnings
    objects = [o for o in scene.objects if np.any(scene.masks == o.mask_id)]
    if len(objects) < 2:
        return (), warnings
    url = endpoint(options.url)
    api_key = os.environ.get(options.api_key_env) or None
    rng = np.random.default_rng(options.seed)
    answers: list[set[tuple[str, str, str]]] = []
    problems: list[str] = []
    for sample in range(max(1, options.samples)):
        numbers = rng.permutation(len(objects)) + 1
        names_by_mark = {int(n): o.name for n, o in zip(numbers, objects)}
        marks = {o.mask_id: int(n) for n, o in zip(numbers, objects)}
        image = draw_marks(scene.photo, scene.masks, marks, rng)
        listing = ", ".join(f"{n}: {o.label}" for n, o in sorted(zip(numbers.tolist(), objects), key=lambda t: t[0]))
        messages: list[dict[str, Any]] = [
            {"role": "user", "content": [
                {"type": "text", "text": PROMPT.format(objects=listing)},
                {"type": "image_url", "image_url": {"url": _data_url(image)}},
            ]},
        ]
        items = None
        for attempt in range(2):
            payload = {"model": options.model, "messages": messages,
                       "temperature": options.temperature, "max_tokens": options.max_tokens}
            try:
                text = _post(url, payload, api_key, options.timeout_s)
            except _Unreachable as e:
                warn(f"VLM relations: {url} failed ({e}); using the geometric graph")
                return (), warnings
            try:
                items = parse_answer(text)
                break
            except ValueError:
                if attempt == 0:
                    messages = [*messages, {"role": "assistant", "content": text},
                                {"role": "user", "content": RETRY_PROMPT}]
        if items is None:
            problems.append(f"sample {sample + 1}: unreadable answer after one retry; not counted")
            continue
        answers.append(_directed_edges(items, names_by_mark, problems))
    for p in dict.fromkeys(problems):
        warn(f"VLM relations: {p}")
    if not answers:
        warn("VLM relations: no readable answer; using the geometric graph")
        return (), warnings
    return vote(answers), warnings


FILTER_PROMPT = """\
The image shows a scene; every candidate detection carries a numeric mark drawn at its centre.
Candidates: {objects}.

Which of the numbered candidates are real, whole physical objects that could be picked up or
stand on their own? Leave out shadows, reflections, patches of table or wall, printed patterns,
parts of another object, and regions that contain no object.

Answer with only a JSON list of the numbers of the real objects, for example [1, 3]."""


def parse_ids(text: str) -> list[int]:
    """The list of integer ids in an answer (a bare list, fenced, in prose, or wrapped in an object).

    Raises:
        ValueError: No JSON list of integers can be found.
    """
    for value in _json_values(text):
        if isinstance(value, dict):
            lists = [v for v in value.values() if isinstance(v, list)]
            if len(lists) != 1:
                continue
            value = lists[0]
        if isinstance(value, list):
            ids = [_as_id(v) for v in value]
            if all(i is not None for i in ids):
                return [int(i) for i in ids]  # type: ignore[arg-type]
    raise ValueError(f"no JSON list of ids in the answer: {text[:120]!r}")


def vlm_real_objects(
    photo: np.ndarray,
    masks: np.ndarray,
    labels: dict[int, str],
    options: VlmOptions,
) -> tuple[set[int], list[str]]:
    """Ask a VLM which detections are real objects (drops spurious segments).

    Each of ``options.samples`` requests shows the Set-of-Mark image with re-drawn colours
    and shuffled numbers; a detection is kept when more than half of the readable answers
    name it.

    Args:
        photo: H x W x 3 uint8.
        masks: H x W instance masks (0 = background).
        labels: ``{mask id: label}`` (missing ids are listed as ``object``).
        options: Endpoint, model and ensemble settings.

    Returns:
        ``(mask ids to keep, warnings)``. When the endpoint fails or no answer can be read,
        every detection is kept and the reason is in ``warnings``.
    """
    warnings: list[str] = []

    def warn(msg: str) -> None:
        log.warning(msg)
        warnings.append(msg)

    ids = [int(i) for i in np.unique(masks) if i != 0]
    if not ids:
        return set(), warnings
    url = endpoint(options.url)
    api_key = os.environ.get(options.api_key_env) or None
    rng = np.random.default_rng(options.seed)
    votes: Counter[int] = Counter()
    answered = 0
    for sample in range(max(1, options.samples)):
        numbers = rng.permutation(len(ids)) + 1
        mask_by_mark = {int(n): mid for n, mid in zip(numbers, ids)}
        image = draw_marks(photo, masks, {mid: int(n) for n, mid in zip(numbers, ids)}, rng)
        listing = ", ".join(f"{n}: {labels.get(mask_by_mark[n], 'object')}" for n in sorted(mask_by_mark))
        messages: list[dict[str, Any]] = [
            {"role": "user", "content": [
                {"type": "text", "text": FILTER_PROMPT.format(objects=listing)},
                {"type": "image_url", "image_url": {"url": _data_url(image)}},
            ]},
        ]
        payload = {"model": options.model, "messages": messages,
                   "temperature": options.temperature, "max_tokens": options.max_tokens}
        try:
            text = _post(url, payload, api_key, options.timeout_s)
        except _Unreachable as e:
            warn(f"VLM detection filter: {url} failed ({e}); keeping every detection")
            return set(ids), warnings
        try:
            named = {mask_by_mark[n] for n in parse_ids(text) if n in mask_by_mark}
        except ValueError:
            warn(f"VLM detection filter: sample {sample + 1} unreadable; not counted")
            continue
        answered += 1
        votes.update(named)
    if not answered:
        warn("VLM detection filter: no readable answer; keeping every detection")
        return set(ids), warnings
    keep = {mid for mid in ids if votes[mid] > answered / 2.0}
    dropped = [mid for mid in ids if mid not in keep]
    if dropped:
        warn("VLM detection filter: dropped " + ", ".join(
            f"{labels.get(m, 'object')} (mask {m}, {votes[m]}/{answered} votes)" for m in dropped))
    return keep, warnings
