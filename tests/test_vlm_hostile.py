"""The VLM client against hostile or broken servers on 127.0.0.1 (no network).

Every failure must end in ``(no result, warnings)``: never an exception, never a hang past
the deadline, never the credentials sent to another origin or written down.
"""

from __future__ import annotations

import base64
import json
import math
import socket
import sys
import threading
import time
import types
import urllib.error
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Self

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_vlm import _ids, _mug_on_plate, _scene

from cast_sim.backends import vlm as vlm_module
from cast_sim.backends.vlm import (
    MAX_RESPONSE_BYTES,
    VlmOptions,
    endpoint,
    redact_url,
    vlm_real_objects,
    vlm_relations,
)
from cast_sim.cli import _option_message
from cast_sim.errors import InputError
from cast_sim.scene import Relation, Scene

KEY = "sk-hostile-test-key"


@pytest.fixture
def scene() -> Scene:
    return _scene()


def _opts(url: str, **kw: object) -> VlmOptions:
    return VlmOptions(url=url, model="test-vlm", **{"samples": 1, "timeout_s": 1.5, **kw})


def _chat(content: object) -> bytes:
    return json.dumps({"choices": [{"message": {"role": "assistant", "content": content}}]}).encode()


def _response(body: bytes, status: str = "200 OK", headers: tuple[str, ...] = ()) -> bytes:
    head = [f"HTTP/1.1 {status}", "Content-Type: application/json", f"Content-Length: {len(body)}",
            "Connection: close", *headers]
    return ("\r\n".join(head) + "\r\n\r\n").encode("latin-1") + body


# ----------------------------------------------------------------------------- servers

Reply = Callable[[socket.socket, threading.Event], None]
"""Writes a reply on the connection (the request is already read); ``stop`` is set at exit."""


def _read_request(conn: socket.socket) -> bytes:
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = conn.recv(65536)
        if not chunk:
            return data
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    length = 0
    for line in head.split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            length = int(value)
    while len(body) < length:
        chunk = conn.recv(65536)
        if not chunk:
            break
        body += chunk
    return head + b"\r\n\r\n" + body


class _Raw:
    """A TCP server that reads each HTTP request and lets ``reply`` write raw bytes back."""

    def __init__(self, reply: Reply, read_request: bool = True) -> None:
        self.reply = reply
        self.read_request = read_request
        self.requests: list[bytes] = []
        self.stop = threading.Event()
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}/v1"
        self.thread = threading.Thread(target=self._serve, daemon=True)

    def _serve(self) -> None:
        while not self.stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(target=self._handle, args=(conn,), daemon=True).start()

    def _handle(self, conn: socket.socket) -> None:
        with conn:
            conn.settimeout(10)
            try:
                if self.read_request:
                    self.requests.append(_read_request(conn))
                self.reply(conn, self.stop)
            except OSError:
                pass

    def __enter__(self) -> Self:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(2)
        self.sock.close()


def _send(data: bytes) -> Reply:
    def reply(conn: socket.socket, stop: threading.Event) -> None:
        conn.sendall(data)
    return reply


Respond = Callable[[BaseHTTPRequestHandler, bytes], None]


class _Http:
    """A ThreadingHTTPServer that records every request's path and Authorization header."""

    def __init__(self, respond: Respond) -> None:
        self.seen: list[dict[str, str | None]] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
                server.seen.append({"method": self.command, "path": self.path,
                                    "auth": self.headers.get("Authorization")})
                try:
                    respond(self, body)
                except (BrokenPipeError, ConnectionResetError):
                    pass

            do_GET = do_POST

            def log_message(self, *args: object) -> None:
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.port = self.httpd.server_address[1]
        self.origin = f"http://127.0.0.1:{self.port}"
        self.url = f"{self.origin}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05},
                                       daemon=True)

    def __enter__(self) -> Self:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


def _send_status(h: BaseHTTPRequestHandler, code: int, body: bytes = b"", reason: str | None = None,
                 headers: tuple[tuple[str, str], ...] = ()) -> None:
    h.send_response(code, reason)
    for name, value in headers:
        h.send_header(name, value)
    h.send_header("Content-Length", str(len(body)))
    h.end_headers()
    h.wfile.write(body)


def _good(h: BaseHTTPRequestHandler, body: bytes) -> None:
    doc = json.loads(body)
    _, text = _mug_on_plate(doc, _ids(doc))
    _send_status(h, 200, _chat(text), headers=(("Content-Type", "application/json"),))


MUG_ON_PLATE = (Relation("plate_0", "mug_0", "support", "stack", "vlm"),)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ----------------------------------------------------------------------------- 1. redirects


@pytest.mark.parametrize("code", [301, 302, 303, 307, 308])
def test_cross_origin_redirect_never_carries_the_key(scene: Scene, monkeypatch: pytest.MonkeyPatch,
                                                     code: int) -> None:
    monkeypatch.setenv("CAST_SIM_VLM_API_KEY", KEY)
    with _Http(_good) as other:
        # The Location carries credentials of its own: the warning names only the origin.
        target = f"http://intruder:pw-in-location@127.0.0.1:{other.port}/v1/chat/completions?t=1"

        def redirect(h: BaseHTTPRequestHandler, body: bytes) -> None:
            _send_status(h, code, headers=(("Location", target),))

        with _Http(redirect) as first:
            rels, warnings = vlm_relations(scene, _opts(first.url))
    assert first.seen and first.seen[0]["auth"] == f"Bearer {KEY}"
    assert all(r["auth"] is None for r in other.seen), other.seen
    assert other.seen == []
    assert rels == ()
    assert len(warnings) == 1
    w = warnings[0]
    assert "redirect refused" in w and "another origin" in w and f"http://127.0.0.1:{other.port}" in w
    assert f"HTTP {code}" in w and "geometric graph" in w
    assert KEY not in w and "pw-in-location" not in w and "intruder" not in w


def test_redirect_to_another_scheme_is_another_origin(scene: Scene, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAST_SIM_VLM_API_KEY", KEY)

    def redirect(h: BaseHTTPRequestHandler, body: bytes) -> None:
        _send_status(h, 307, headers=(("Location", f"https://127.0.0.1:{h.server.server_address[1]}/v1"),))

    with _Http(redirect) as srv:
        rels, warnings = vlm_relations(scene, _opts(srv.url))
    assert rels == () and len(warnings) == 1
    assert "another origin" in warnings[0] and f"https://127.0.0.1:{srv.port}" in warnings[0]
    assert len(srv.seen) == 1


def test_same_origin_307_is_followed_with_the_key(scene: Scene, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAST_SIM_VLM_API_KEY", KEY)

    def respond(h: BaseHTTPRequestHandler, body: bytes) -> None:
        if h.path.startswith("/v1/"):
            _send_status(h, 307, headers=(("Location", "/v2/chat/completions"),))
        else:
            _good(h, body)

    with _Http(respond) as srv:
        rels, warnings = vlm_relations(scene, _opts(srv.url))
    assert rels == MUG_ON_PLATE and warnings == []
    assert [(r["method"], r["path"], r["auth"]) for r in srv.seen] == [
        ("POST", "/v1/chat/completions", f"Bearer {KEY}"), ("POST", "/v2/chat/completions", f"Bearer {KEY}")]


def test_same_origin_302_and_redirect_loops_are_refused(scene: Scene) -> None:
    def to_get(h: BaseHTTPRequestHandler, body: bytes) -> None:
        _send_status(h, 302, headers=(("Location", "/v2/chat/completions"),))

    with _Http(to_get) as srv:
        rels, warnings = vlm_relations(scene, _opts(srv.url))
    assert rels == () and len(warnings) == 1
    assert "redirect refused: HTTP 302" in warnings[0] and "GET" in warnings[0]
    assert len(srv.seen) == 1

    def loop(h: BaseHTTPRequestHandler, body: bytes) -> None:
        _send_status(h, 308, headers=(("Location", h.path),))

    with _Http(loop) as srv:
        rels, warnings = vlm_relations(scene, _opts(srv.url))
    assert rels == () and len(warnings) == 1 and "more than 3 redirects" in warnings[0]
    assert len(srv.seen) == 4


# ----------------------------------------------------------------------------- 2. deadlines


def _trickle(head: bytes, step: bytes, period_s: float = 0.3, for_s: float = 6.0) -> Reply:
    def reply(conn: socket.socket, stop: threading.Event) -> None:
        conn.sendall(head)
        end = time.monotonic() + for_s
        while not stop.is_set() and time.monotonic() < end:
            conn.sendall(step)
            time.sleep(period_s)
    return reply


@pytest.mark.parametrize("reply", [
    _trickle(b"HTTP/1.1 200 OK\r\nContent-Length: 1000\r\n\r\n", b" "),  # the body, byte by byte
    _trickle(b"HTTP/1.1 200 OK\r\nX-Slow: ", b"a"),  # a header that never ends
], ids=["body", "headers"])
def test_trickling_server_is_abandoned_at_the_deadline(scene: Scene, reply: Reply) -> None:
    with _Raw(reply) as srv:
        t0 = time.monotonic()
        rels, warnings = vlm_relations(scene, _opts(srv.url, timeout_s=1.0))
        elapsed = time.monotonic() - t0
    assert 0.9 <= elapsed < 3.0, elapsed
    assert rels == () and len(warnings) == 1
    assert "no complete answer within 1 s" in warnings[0] and "geometric graph" in warnings[0]


def test_the_ensemble_has_an_overall_budget(scene: Scene) -> None:
    # Every answer is unreadable and comes after 0.28 s, within the 0.4 s deadline of one
    # request; each sample takes two requests, so 5 samples would take 10 x 0.28 = 2.8 s,
    # past the budget of 0.4 s x (5 + 1) = 2.4 s.
    def slow_garbage(h: BaseHTTPRequestHandler, body: bytes) -> None:
        time.sleep(0.28)
        _send_status(h, 200, _chat("no idea"))

    with _Http(slow_garbage) as srv:
        t0 = time.monotonic()
        rels, warnings = vlm_relations(scene, _opts(srv.url, samples=5, timeout_s=0.4))
        elapsed = time.monotonic() - t0
    assert elapsed < 2.9, elapsed
    assert rels == ()
    assert any("2.4 s budget ran out" in w for w in warnings), warnings
    assert len(srv.seen) < 10


# ----------------------------------------------------------------------------- 3. size cap


def _endless(head: bytes, chunk: bytes) -> Reply:
    def reply(conn: socket.socket, stop: threading.Event) -> None:
        conn.sendall(head)
        sent = 0
        while not stop.is_set() and sent < 8 * MAX_RESPONSE_BYTES:
            conn.sendall(chunk)
            sent += len(chunk)
    return reply


def _hang(head: bytes) -> Reply:
    def reply(conn: socket.socket, stop: threading.Event) -> None:
        conn.sendall(head)
        stop.wait(6)
    return reply


BLOCK = b"x" * 65536


@pytest.mark.parametrize("reply", [
    _hang(f"HTTP/1.1 200 OK\r\nContent-Length: {10**12}\r\n\r\n{{".encode()),
    _endless(b"HTTP/1.1 200 OK\r\nConnection: close\r\n\r\n", BLOCK),
    _endless(b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n", b"10000\r\n" + BLOCK + b"\r\n"),
], ids=["huge-content-length", "endless", "endless-chunked"])
def test_bodies_are_capped(scene: Scene, reply: Reply) -> None:
    with _Raw(reply) as srv:
        t0 = time.monotonic()
        rels, warnings = vlm_relations(scene, _opts(srv.url, timeout_s=5.0))
        elapsed = time.monotonic() - t0
    assert elapsed < 4.0, elapsed
    assert rels == () and len(warnings) == 1
    assert "answer too large" in warnings[0] and "4 MiB" in warnings[0]


# ----------------------------------------------------------------------------- 4. malformed


MALFORMED = {
    "bad-status-line": (b"HTTX/9 abc\r\n\r\n", "status line"),
    "bad-status-code": (b"HTTP/1.1 2x0 OK\r\n\r\n", "status line"),
    "closed-without-answer": (b"", "without answering"),
    "truncated": (b"HTTP/1.1 200 OK\r\nContent-Length: 1000\r\n\r\n" + _chat("[]")[:20], "ends after 20 of"),
    "truncated-chunked": (b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\n100\r\nabc", "ends early"),
    "bad-chunk-size": (b"HTTP/1.1 200 OK\r\nTransfer-Encoding: chunked\r\n\r\nzz\r\n", "malformed reply"),
    "header-too-long": (b"HTTP/1.1 200 OK\r\nX-Long: " + b"a" * 70000 + b"\r\n\r\n", "malformed reply"),
    "too-many-headers": (b"HTTP/1.1 200 OK\r\n" + b"X-H: 1\r\n" * 150 + b"\r\n", "malformed reply"),
    "not-json": (_response(b"hello, not JSON"), "not valid JSON"),
    "not-utf8": (_response(b"\xff\xfe{}"), "not UTF-8"),
    "nan": (_response(b'{"choices": [{"message": {"content": NaN}}]}'), "not a finite number"),
    "deeply-nested-body": (_response(b"[" * 100000), "nested deeper"),
    "deep-inside-choices": (_response(b'{"choices": ' + b"[" * 100 + b"]" * 100 + b"}"), "nested deeper"),
    "not-chat-completion": (_response(b'{"foo": 1}'), "not an OpenAI chat-completions response"),
    "no-choices": (_response(b'{"choices": []}'), "not an OpenAI chat-completions response"),
    "error-document": (_response(b'{"error": {"message": "[bold]quota[/]"}}'), "[bold]quota[/]"),
    "content-list-of-numbers": (_response(_chat([1, 2])), "part that is a number"),
    "content-part-text-not-str": (_response(_chat([{"type": "text", "text": {"a": 1}}])), "JSON object"),
    "content-dict": (_response(_chat({"text": "[]"})), "content is a JSON object"),
    "content-number": (_response(_chat(42)), "content is a number"),
    "content-bool": (_response(_chat(True)), "content is a boolean"),
}


@pytest.mark.parametrize("name", list(MALFORMED))
def test_malformed_reply_is_one_warning(scene: Scene, name: str) -> None:
    data, needle = MALFORMED[name]
    with _Raw(_send(data)) as srv:
        t0 = time.monotonic()
        rels, warnings = vlm_relations(scene, _opts(srv.url, samples=3))
        elapsed = time.monotonic() - t0
    assert rels == ()
    assert len(warnings) == 1, warnings
    assert "malformed reply" in warnings[0] and needle in warnings[0] and "geometric graph" in warnings[0]
    assert len(srv.requests) == 1  # the first malformed reply ends the call
    assert elapsed < 1.4, elapsed  # not a timeout


@pytest.mark.parametrize("name", ["bad-status-line", "content-list-of-numbers", "deeply-nested-body"])
def test_malformed_reply_keeps_every_detection(scene: Scene, name: str) -> None:
    with _Raw(_send(MALFORMED[name][0])) as srv:
        keep, warnings = vlm_real_objects(scene.photo, scene.masks, {1: "plate", 2: "mug", 3: "book"},
                                          _opts(srv.url, samples=3))
    assert keep == {1, 2, 3}
    assert len(warnings) == 1 and "malformed reply" in warnings[0] and "keeping every detection" in warnings[0]


@pytest.mark.parametrize("reason", ["[bold]x[/]", "[/x]"])
def test_markup_in_the_reason_phrase_is_carried_literally(scene: Scene, reason: str) -> None:
    data = f"HTTP/1.1 500 {reason}\x1b[31m\r\nContent-Length: 0\r\n\r\n".encode("latin-1")
    with _Raw(_send(data)) as srv:
        rels, warnings = vlm_relations(scene, _opts(srv.url))
    assert rels == () and len(warnings) == 1
    assert f"HTTP 500 {reason}\\x1b[31m" in warnings[0]  # the ESC is shown, not sent to the terminal
    assert "\x1b" not in warnings[0]


def test_markup_and_brackets_in_the_answer(scene: Scene) -> None:
    with _Raw(_send(_response(_chat("[/x] is on [bold]the plate")))) as srv:
        rels, warnings = vlm_relations(scene, _opts(srv.url))
    assert rels == ()
    assert len(srv.requests) == 2  # the retry
    assert any("unreadable" in w and "[/x] is on [bold]the plate" in w for w in warnings), warnings

    def deep(conn: socket.socket, stop: threading.Event) -> None:
        conn.sendall(_response(_chat("[" * 100000)))

    with _Raw(deep) as srv:
        t0 = time.monotonic()
        rels, warnings = vlm_relations(scene, _opts(srv.url))
        elapsed = time.monotonic() - t0
    assert rels == () and any("unreadable" in w for w in warnings) and elapsed < 3.0, elapsed


def test_http_error_carries_the_server_message(scene: Scene) -> None:
    def not_found(h: BaseHTTPRequestHandler, body: bytes) -> None:
        _send_status(h, 404, json.dumps({"error": {"message": "model 'x' not found"}}).encode())

    with _Http(not_found) as srv:
        rels, warnings = vlm_relations(scene, _opts(srv.url))
    assert rels == () and len(warnings) == 1
    assert "HTTP 404 Not Found: model 'x' not found" in warnings[0]


# ----------------------------------------------------------------------------- 5. redaction


def test_redact_url() -> None:
    assert redact_url("http://user:secret@127.0.0.1:8000/v1?key=abc") == "http://***@127.0.0.1:8000/v1?key=***"
    assert redact_url("https://h/v1?api-version=1&sig=s1&flag&empty=") == "https://h/v1?api-version=***&sig=***&***&empty="
    assert redact_url("http://h:8000/v1") == "http://h:8000/v1"
    assert redact_url("http://h/p@th?x=1#frag") == "http://h/p@th?x=***#***"
    assert redact_url("http://a@b:pw@h/") == "http://***@h/"
    # Not a URL: still redacted, never an exception.
    assert redact_url("http://u:pw@[::1") == "http://***@[::1"
    assert redact_url("u:pw@h:99999/v1?token=t") == "u:***@h:99999/v1?token=***"
    assert endpoint("http://h/v1?key=abc") == "http://h/v1/chat/completions?key=abc"


_SECRET = st.text("QZJX", min_size=1, max_size=8).map(lambda s: "Q" + s)


@settings(max_examples=150, deadline=None)
@given(user=_SECRET, password=_SECRET, values=st.lists(_SECRET, min_size=1, max_size=3),
       noise=st.text(max_size=30))
def test_redact_url_hides_every_credential(user: str, password: str, values: list[str], noise: str) -> None:
    query = "&".join(f"p{i}={v}" for i, v in enumerate(values))
    out = redact_url(f"http://{user}:{password}@host.example:8000/v1?{query}")
    assert "Q" not in out and out.startswith("http://***@host.example:8000/v1?p0=***")
    redact_url(noise)  # any text: no exception


def test_credentials_in_the_url(scene: Scene, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("CAST_SIM_VLM_API_KEY", raising=False)
    with _Http(_good) as srv:
        url = f"http://user:secret@127.0.0.1:{srv.port}/v1?key=abc"
        rels, warnings = vlm_relations(scene, _opts(url))
        monkeypatch.setenv("CAST_SIM_VLM_API_KEY", KEY)
        vlm_relations(scene, _opts(url))
    assert rels == MUG_ON_PLATE and warnings == []
    basic = "Basic " + base64.b64encode(b"user:secret").decode()
    assert [(r["path"], r["auth"]) for r in srv.seen] == [
        ("/v1/chat/completions?key=abc", basic),  # the userinfo goes as Basic auth
        ("/v1/chat/completions?key=abc", f"Bearer {KEY}"),  # the API key wins over it
    ]

    def fail(h: BaseHTTPRequestHandler, body: bytes) -> None:
        _send_status(h, 500)

    with _Http(fail) as srv:
        _, warnings = vlm_relations(scene, _opts(f"http://user:secret@127.0.0.1:{srv.port}/v1?key=abc"))
    refused = f"http://user:secret@127.0.0.1:{_free_port()}/v1?key=abc"
    _, more = vlm_real_objects(scene.photo, scene.masks, {}, _opts(refused))
    warnings += more
    assert len(warnings) == 2 and "HTTP 500" in warnings[0] and "refused" in warnings[1]
    assert f"http://***@127.0.0.1:{srv.port}/v1/chat/completions?key=***" in warnings[0]
    for w in warnings:
        assert "secret" not in w and "abc" not in w and KEY not in w


def test_correction_record_has_the_redacted_url(scene: Scene, monkeypatch: pytest.MonkeyPatch) -> None:
    from cast_sim.correct import correct
    from cast_sim.correct.options import CorrectOptions
    from cast_sim.correct.report import Corrected, CorrectionReport

    # The pose optimiser and the graph merge are not under test: stand-ins keep this fast.
    report = CorrectionReport((), {}, (), 0, 0.0, (), {})
    optimize = types.ModuleType("cast_sim.correct.optimize")
    optimize.correct_poses = lambda scene, options, progress=None: Corrected(scene, report)  # type: ignore[attr-defined]
    relations = types.ModuleType("cast_sim.correct.relations")
    relations.merge_relations = lambda found, user: ((*found, *user), [])  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "cast_sim.correct.optimize", optimize)
    monkeypatch.setitem(sys.modules, "cast_sim.correct.relations", relations)
    monkeypatch.delenv("CAST_SIM_VLM_API_KEY", raising=False)

    def fail(h: BaseHTTPRequestHandler, body: bytes) -> None:
        _send_status(h, 503)

    for respond in (_good, fail):
        with _Http(respond) as srv:
            url = f"http://user:secret@127.0.0.1:{srv.port}/v1?key=abc"
            out = correct(scene, CorrectOptions(vlm=_opts(url)))
        record = out.correction["vlm"]
        assert record["url"] == f"http://***@127.0.0.1:{srv.port}/v1?key=***"
        text = json.dumps({"correction": out.correction, "warnings": list(out.warnings)})
        assert "secret" not in text and "abc" not in text
    assert any("HTTP 503" in w for w in out.warnings)


# ----------------------------------------------------------------------------- 6. failure classes


def test_connection_refused_is_reported_as_such(scene: Scene) -> None:
    t0 = time.monotonic()
    rels, warnings = vlm_relations(scene, _opts(f"http://127.0.0.1:{_free_port()}/v1"))
    assert time.monotonic() - t0 < 1.0
    assert rels == () and len(warnings) == 1
    assert "connection refused" in warnings[0] and "within" not in warnings[0]


def test_tls_to_a_plain_server_is_a_tls_error(scene: Scene) -> None:
    def plain(conn: socket.socket, stop: threading.Event) -> None:
        conn.recv(4096)  # the ClientHello
        conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")
        stop.wait(2)

    with _Raw(plain, read_request=False) as srv:
        rels, warnings = vlm_relations(scene, _opts(f"https://127.0.0.1:{srv.port}/v1"))
    assert rels == () and len(warnings) == 1 and "TLS error" in warnings[0]


def test_dns_failure_is_named() -> None:
    # Resolving a name needs a resolver; the classification is checked on the error itself.
    err = urllib.error.URLError(socket.gaierror(socket.EAI_NONAME, "Name or service not known"))
    problem = vlm_module._network_problem(err, time.monotonic() + 60, 1.0)
    assert str(problem).startswith("DNS lookup failed (Name or service not known)")


def test_bad_api_key_is_a_warning(scene: Scene, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CAST_SIM_VLM_API_KEY", "sk-line\nInjected: header")
    rels, warnings = vlm_relations(scene, _opts(f"http://127.0.0.1:{_free_port()}/v1"))
    assert rels == () and len(warnings) == 1
    assert "$CAST_SIM_VLM_API_KEY" in warnings[0] and "Injected" not in warnings[0]


# ----------------------------------------------------------------------------- 7. options


@pytest.mark.parametrize("url", [
    "http://", "ftp://x", "http://h:99999/v1", "http://[::1", "http:// spaces", "http://h/v1\n",
    "http://h:0/v1", "http://h:abc/v1", "", "127.0.0.1:8000/v1", "http://a..b/v1", "http://:80/v1",
])
def test_bad_urls_are_refused(url: str) -> None:
    with pytest.raises(InputError) as info:
        VlmOptions(url=url, model="m")
    msg = str(info.value)
    assert msg.startswith("VlmOptions.url must be an http:// or https:// URL"), msg
    assert msg.endswith(f"got {url!r}"), msg
    said = _option_message(info.value, {"seed": 0})  # as the CLI says it
    assert said.startswith(f"--vlm-url {url}: expected an http:// or https:// URL"), said


def test_bad_url_message_is_redacted() -> None:
    with pytest.raises(InputError) as info:
        VlmOptions(url="http://user:secret@h:99999/v1?key=abc", model="m")
    msg = str(info.value)
    assert msg.endswith("got 'http://***@h:99999/v1?key=***'") and "1-65535" in msg, msg
    assert "secret" not in msg and "abc" not in msg
    said = _option_message(info.value, {"seed": 0})
    assert said.startswith("--vlm-url http://***@h:99999/v1?key=***: expected") and "1-65535" in said
    assert "secret" not in said and "abc" not in said


@pytest.mark.parametrize(("field", "value", "flag"), [
    ("timeout_s", math.nan, "--vlm-timeout"), ("timeout_s", math.inf, "--vlm-timeout"),
    ("timeout_s", 0.0, "--vlm-timeout"), ("timeout_s", -1, "--vlm-timeout"),
    ("timeout_s", 1e9, "--vlm-timeout"), ("timeout_s", True, "--vlm-timeout"), ("timeout_s", "5", "--vlm-timeout"),
    ("samples", 0, "--vlm-samples"), ("samples", -1, "--vlm-samples"), ("samples", 1.5, "--vlm-samples"),
    ("samples", True, "--vlm-samples"), ("samples", 1000, "--vlm-samples"),
    ("model", "", "--vlm-model"), ("model", "  ", "--vlm-model"), ("model", "a\nb", "--vlm-model"),
    ("temperature", math.nan, "VlmOptions.temperature"), ("temperature", -0.1, "VlmOptions.temperature"),
    ("max_tokens", 0, "VlmOptions.max_tokens"), ("max_tokens", 2.0, "VlmOptions.max_tokens"),
    ("seed", 1.5, "--seed"), ("api_key_env", "", "VlmOptions.api_key_env"),
])
def test_bad_options_are_refused(field: str, value: object, flag: str) -> None:
    kw: dict[str, object] = {"url": "http://127.0.0.1:8000/v1", "model": "m", field: value}
    with pytest.raises(InputError) as info:
        VlmOptions(**kw)  # type: ignore[arg-type]
    msg = str(info.value)
    assert msg.startswith(f"VlmOptions.{field} must be ") and msg.endswith(f"got {value!r}"), msg
    said = _option_message(info.value, {"seed": 0})  # as the CLI says it: with the flag, if any
    assert said.startswith(f"{flag} {value}: expected" if flag.startswith("--") else f"{flag} must be "), said


@pytest.mark.parametrize("url", [
    "http://127.0.0.1:8000/v1", "https://api.example.com/v1/", "http://[::1]:8000/v1",
    "http://user:pw@h/v1?key=x", "HTTP://H/v1", "http://h:/v1", "http://bücher.example/v1",
])
def test_good_urls_are_accepted(url: str) -> None:
    VlmOptions(url=url, model="m", samples=np.int64(3), timeout_s=np.float32(2.5), seed=-7)
