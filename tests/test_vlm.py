"""VLM relation graph against a local OpenAI-compatible server (no network)."""

from __future__ import annotations

import base64
import io
import json
import re
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
import trimesh
from PIL import Image

from cast_sim.backends.som import draw_marks, mark_centre
from cast_sim.backends.vlm import FINE_RELATIONS, VlmOptions, endpoint, parse_answer, vlm_relations
from cast_sim.scene import Camera, Relation, Scene, SceneObject

Answer = Callable[[dict, dict[str, int]], tuple[int, str]]
"""(request body, {label: mark id}) -> (HTTP status, assistant text)."""


def _scene() -> Scene:
    rng = np.random.default_rng(1)
    h, w = 120, 160
    photo = rng.integers(60, 200, (h, w, 3), dtype=np.uint8)
    masks = np.zeros((h, w), np.uint16)
    masks[70:110, 20:140] = 1  # plate
    masks[30:70, 60:100] = 2  # mug, on the plate
    masks[20:60, 120:150] = 3  # book, leaning on nothing in particular
    objs = []
    for mid, label in ((1, "plate"), (2, "mug"), (3, "book")):
        objs.append(SceneObject(name=f"{label}_0", label=label, mask_id=mid,
                                mesh=trimesh.creation.box((0.1, 0.1, 0.1)),
                                world_from_object=np.eye(4), initial_world_from_object=np.eye(4)))
    cam = Camera(width=w, height=h, fx=150.0, fy=150.0, cx=w / 2, cy=h / 2)
    return Scene(camera=cam, objects=tuple(objs), photo=photo, masks=masks)


def _ids(body: dict) -> dict[str, int]:
    text = body["messages"][0]["content"][0]["text"]
    listing = re.search(r"Marked objects: (.*)\.", text).group(1)
    return {label: int(n) for n, label in re.findall(r"(\d+): (\w+)", listing)}


class _Server:
    def __init__(self, answers: list[Answer], delay_s: float = 0.0) -> None:
        self.answers = answers
        self.delay_s = delay_s
        self.requests: list[dict] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                body["_path"] = self.path
                body["_auth"] = self.headers.get("Authorization")
                server.requests.append(body)
                if server.delay_s:
                    time.sleep(server.delay_s)
                k = min(len(server.requests), len(server.answers)) - 1
                status, text = server.answers[k](body, _ids(body))
                doc = {"choices": [{"message": {"role": "assistant", "content": text}}]}
                data = json.dumps(doc).encode() if status == 200 else b'{"error": "boom"}'
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):
                    pass

            def log_message(self, *args: object) -> None:
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self) -> _Server:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


def _mug_on_plate(body: dict, ids: dict[str, int]) -> tuple[int, str]:
    return 200, json.dumps([{"pair": [ids["mug"], ids["plate"]], "relationship": "Stack",
                             "reason": "the mug stands on the plate"}])


def _opts(url: str, **kw: object) -> VlmOptions:
    return VlmOptions(url=url, model="test-vlm", **{"samples": 3, "timeout_s": 5.0, **kw})


@pytest.fixture
def scene() -> Scene:
    return _scene()


def _decode_image(body: dict) -> np.ndarray:
    part = body["messages"][0]["content"][1]
    assert part["type"] == "image_url"
    prefix, b64 = part["image_url"]["url"].split(",", 1)
    assert prefix == "data:image/png;base64"
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(b64))).convert("RGB"))


def test_good_answers_give_vlm_support(scene: Scene, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAST_SIM_VLM_API_KEY", "sk-test")
    with _Server([_mug_on_plate]) as srv:
        rels, warnings = vlm_relations(scene, _opts(srv.url))
    assert rels == (Relation("plate_0", "mug_0", "support", "stack", "vlm"),)
    assert warnings == []
    assert len(srv.requests) == 3
    orders = set()
    for body in srv.requests:
        assert body["_path"] == "/v1/chat/completions"
        assert body["_auth"] == "Bearer sk-test"
        assert body["model"] == "test-vlm"
        text = body["messages"][0]["content"][0]["text"]
        for name in FINE_RELATIONS:
            assert name in text
        img = _decode_image(body)
        assert img.shape == scene.photo.shape
        # A mark is drawn at each object's centre; pixels far from every mask are untouched.
        for o in scene.objects:
            u, v = mark_centre(scene.masks == o.mask_id)
            assert np.any(img[v - 2:v + 3, u - 2:u + 3] != scene.photo[v - 2:v + 3, u - 2:u + 3])
        assert np.array_equal(img[5:15, 5:15], scene.photo[5:15, 5:15])
        orders.add(tuple(sorted(_ids(body).items())))
    assert len(orders) > 1, "ids are shuffled between samples"


def test_fenced_answer_with_trailing_text(scene: Scene) -> None:
    def fenced(body: dict, ids: dict[str, int]) -> tuple[int, str]:
        inner = json.dumps([{"pair": [str(ids["book"]), f"#{ids['plate']}"], "relationship": "lean",
                             "reason": "leans"}])
        return 200, f"Here you go:\n```json\n{inner}\n```\nLet me know if you need more."

    with _Server([fenced]) as srv:
        rels, _ = vlm_relations(scene, _opts(srv.url))
    assert rels == (Relation("plate_0", "book_0", "support", "lean", "vlm"),)


def test_garbage_is_retried_once(scene: Scene) -> None:
    def garbage(body: dict, ids: dict[str, int]) -> tuple[int, str]:
        return 200, "I think the mug is on the plate [but not sure"

    with _Server([garbage, _mug_on_plate]) as srv:
        rels, warnings = vlm_relations(scene, _opts(srv.url, samples=1))
    assert len(srv.requests) == 2
    retry = srv.requests[1]["messages"]
    assert retry[-2]["role"] == "assistant" and "JSON" in retry[-1]["content"]
    assert rels == (Relation("plate_0", "mug_0", "support", "stack", "vlm"),)
    assert warnings == []


def test_garbage_twice_is_not_counted(scene: Scene) -> None:
    def garbage(body: dict, ids: dict[str, int]) -> tuple[int, str]:
        return 200, "no idea"

    with _Server([garbage]) as srv:
        rels, warnings = vlm_relations(scene, _opts(srv.url, samples=2))
    assert len(srv.requests) == 4
    assert rels == ()
    assert any("unreadable" in w for w in warnings) and any("geometric graph" in w for w in warnings)


def test_http_500_falls_back(scene: Scene) -> None:
    with _Server([lambda b, i: (500, "")]) as srv:
        rels, warnings = vlm_relations(scene, _opts(srv.url))
    assert rels == ()
    assert len(warnings) == 1 and "HTTP 500" in warnings[0] and "geometric" in warnings[0]


def test_timeout_falls_back(scene: Scene) -> None:
    with _Server([_mug_on_plate], delay_s=1.5) as srv:
        rels, warnings = vlm_relations(scene, _opts(srv.url, timeout_s=0.5))
    assert rels == ()
    assert len(srv.requests) == 1
    assert "0.5 s" in warnings[0]


def test_refused_connection_falls_back(scene: Scene) -> None:
    with _Server([_mug_on_plate]) as srv:
        url = srv.url
    rels, warnings = vlm_relations(scene, _opts(url, timeout_s=0.5))
    assert rels == () and "geometric" in warnings[0]


def test_majority_vote_and_contact_folding(scene: Scene) -> None:
    # 3 of 5 answers: mug on plate; 2 of 5: a spurious book-on-mug; book and plate are
    # given both ways in 4 of 5 (-> contact).
    def answer(k: int) -> Answer:
        def f(body: dict, ids: dict[str, int]) -> tuple[int, str]:
            items = []
            if k < 3:
                items.append({"pair": [ids["mug"], ids["plate"]], "relationship": "Stack", "reason": ""})
            else:
                items.append({"pair": [ids["book"], ids["mug"]], "relationship": "Stack", "reason": ""})
            if k < 4:
                items.append({"pair": [ids["book"], ids["plate"]], "relationship": "Lean", "reason": ""})
                items.append({"pair": [ids["plate"], ids["book"]], "relationship": "Lean", "reason": ""})
            return 200, json.dumps(items)
        return f

    with _Server([answer(k) for k in range(5)]) as srv:
        rels, _ = vlm_relations(scene, _opts(srv.url, samples=5))
    assert len(srv.requests) == 5
    by_pair = {frozenset((r.parent, r.child)): r for r in rels}
    assert set(by_pair) == {frozenset(("mug_0", "plate_0")), frozenset(("book_0", "plate_0"))}
    assert by_pair[frozenset(("mug_0", "plate_0"))] == Relation("plate_0", "mug_0", "support", "stack", "vlm")
    assert by_pair[frozenset(("book_0", "plate_0"))].kind == "contact"
    assert all(r.source == "vlm" for r in rels)


def test_edge_point_is_contact_and_unknown_ids_are_reported(scene: Scene) -> None:
    def f(body: dict, ids: dict[str, int]) -> tuple[int, str]:
        return 200, json.dumps({"relations": [
            {"pair": [ids["book"], ids["mug"]], "relationship": "Edge/Point", "reason": "corner"},
            {"pair": [ids["mug"], 9], "relationship": "Stack", "reason": "?"},
            {"pair": [ids["mug"], ids["plate"]], "relationship": "Floating", "reason": "?"},
        ]})

    with _Server([f]) as srv:
        rels, warnings = vlm_relations(scene, _opts(srv.url))
    assert rels == (Relation("mug_0", "book_0", "contact", "edge", "vlm"),)
    assert any("not two different marked ids" in w for w in warnings)
    assert any("'Floating'" in w for w in warnings)


def test_parse_answer_variants() -> None:
    good = [{"pair": [1, 2], "relationship": "Stack", "reason": "x"}]
    assert parse_answer(json.dumps(good)) == good
    assert parse_answer("```\n" + json.dumps(good) + "\n``` trailing") == good
    assert parse_answer("Sure! " + json.dumps(good) + " Hope this helps [1].") == good
    assert parse_answer(json.dumps(good[0])) == good
    assert parse_answer("[]") == []
    with pytest.raises(ValueError):
        parse_answer("nothing here {oops")
    assert endpoint("http://h/v1/") == "http://h/v1/chat/completions"
    assert endpoint("http://h/x/chat/completions") == "http://h/x/chat/completions"


def test_marks_recoloured_per_draw(scene: Scene) -> None:
    rng = np.random.default_rng(0)
    marks = {1: 1, 2: 2, 3: 3}
    a = draw_marks(scene.photo, scene.masks, marks, rng)
    b = draw_marks(scene.photo, scene.masks, marks, rng)
    assert a.shape == scene.photo.shape and not np.array_equal(a, b)
    # The mark of a ring-shaped mask lands on the ring, not in its hole.
    ring = np.zeros((50, 50), bool)
    ring[5:45, 5:45] = True
    ring[15:35, 15:35] = False
    u, v = mark_centre(ring)
    assert ring[v, u]
