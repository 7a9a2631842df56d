"""Relation graph from a vision-language model (docs/method.md, "Relation graph").

The photo is shown with Set-of-Mark ids (:mod:`cast_sim.backends.som`) to any
OpenAI-compatible chat-completions endpoint, which is asked for every pair of
objects in contact and one of six fine relations. Several samples are drawn with
re-drawn colours and shuffled ids; a directed relation is kept when more than
half of the valid answers name it. Network failures never crash the pipeline:
they return no relations plus one warning, and the geometric graph stands.

The endpoint is trusted with the credentials, not with the client's safety:

- The API key (``$CAST_SIM_VLM_API_KEY``, sent as a bearer token) or the
  ``user:password@`` of the URL (sent as HTTP Basic auth when no API key is set) goes
  to the configured origin only. A redirect to another scheme, host or port is refused;
  a 307/308 redirect on the same origin is followed with the same method, body and
  headers; a same-origin 301/302/303 is refused, since it would turn the POST into a GET.
- ``VlmOptions.timeout_s`` is a deadline for each request as a whole (connecting,
  sending, and reading the whole answer), and the ensemble has an overall budget.
- Bodies above :data:`MAX_RESPONSE_BYTES` are refused; JSON is parsed with
  :func:`cast_sim.jsonfile.parse_json` (strict, bounded nesting).
- Every malformed reply (status line, headers, truncated or garbled body, not JSON,
  not a chat completion) is one warning whose reason starts ``malformed reply``.
- Every URL written to a warning, log line or ``scene.json`` goes through
  :func:`redact_url`.
"""

from __future__ import annotations

import base64
import functools
import http.client
import io
import json
import logging
import os
import re
import socket
import ssl
import time
import urllib.error
import urllib.parse
import urllib.request
from collections import Counter
from collections.abc import Iterator
from typing import Any

import numpy as np
from PIL import Image

from cast_sim.backends.options import (  # noqa: F401 - the limits and redact_url: importable from here
    _DEFAULT_PORTS,
    MAX_SAMPLES,
    MAX_TIMEOUT_S,
    VlmOptions,
    redact_url,
)
from cast_sim.backends.som import draw_marks
from cast_sim.diagnostics import Diagnostics
from cast_sim.display import printable
from cast_sim.jsonfile import MAX_DEPTH, parse_json
from cast_sim.scene import Relation, Scene

log = logging.getLogger(__name__)

# --------------------------------------------------------------------------- limits

#: Largest response body read, bytes. A chat answer of ``max_tokens`` tokens is a few
#: KiB; 4 MiB leaves room for verbose servers (usage, logprobs) and bounds the memory a
#: hostile server can make the client hold. A larger body is refused with a warning.
MAX_RESPONSE_BYTES = 4 * 2**20
#: Bytes of an HTTP error body read for the server's error message.
MAX_ERROR_BODY_BYTES = 64 * 2**10
#: Bytes asked of the socket per read; the deadline is checked before every read.
READ_CHUNK_BYTES = 64 * 2**10
#: Same-origin 307/308 redirects followed per request.
MAX_REDIRECTS = 3
#: The ensemble's time budget is ``timeout_s * (samples + SPARE_REQUESTS)``: one request
#: per sample plus room for retries of unreadable answers.
SPARE_REQUESTS = 1
#: Longest stretch of an answer searched for JSON, characters (1024 tokens are about 4 KiB).
MAX_ANSWER_CHARS = 256 * 2**10
#: Most ``[`` / ``{`` positions of one answer tried as the start of a JSON value; bounds
#: the work on an answer made of brackets.
MAX_JSON_STARTS = 256
#: Characters of server text (reason phrase, error message, answer) quoted in a warning.
QUOTE_CHARS = 200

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


# --------------------------------------------------------------------------- URLs



def endpoint(url: str) -> str:
    """The chat-completions URL for ``url`` (kept as given when its path already ends so)."""
    try:
        parts = urllib.parse.urlsplit(url)
    except ValueError:
        parts = None
    if parts is None or not parts.netloc:
        url = url.rstrip("/")
        return url if url.endswith("/chat/completions") else f"{url}/chat/completions"
    path = parts.path.rstrip("/")
    if not path.endswith("/chat/completions"):
        path += "/chat/completions"
    return urllib.parse.urlunsplit(parts._replace(path=path, fragment=""))


def _origin(parts: urllib.parse.SplitResult) -> tuple[str, str, int | None]:
    """(scheme, host, port) of a URL, the port made explicit.

    Raises:
        ValueError: The port is not a number in 0-65535.
    """
    scheme = parts.scheme.lower()
    return scheme, (parts.hostname or "").lower(), parts.port or _DEFAULT_PORTS.get(scheme)


def _origin_text(origin: tuple[str, str, int | None]) -> str:
    scheme, host, port = origin
    host = f"[{host}]" if ":" in host else host
    return _printable(f"{scheme}://{host}" + ("" if port is None else f":{port}"))


def _ascii(text: str) -> str:
    """``text`` with every non-ASCII character percent-encoded (UTF-8), as a request line needs."""
    return re.sub(r"[^\x21-\x7e]", lambda m: urllib.parse.quote(m.group(), safe=""), text)


def _request_url(parts: urllib.parse.SplitResult) -> str:
    """The URL urllib is given: no userinfo (it goes into a header), no fragment, ASCII path."""
    host = parts.netloc.rpartition("@")[2]
    return urllib.parse.urlunsplit((parts.scheme.lower(), host, _ascii(parts.path) or "/",
                                    _ascii(parts.query), ""))


def _printable(text: object, limit: int = QUOTE_CHARS) -> str:
    """Server text for a warning: cut to ``limit`` characters, control codes shown as escapes.

    Markup such as ``[bold]`` stays literal; the console escapes it when printing.
    """
    s = str(text)
    return printable(s[:limit] + "..." if len(s) > limit else s)


# --------------------------------------------------------------------------- options


# --------------------------------------------------------------------------- HTTP


class _Unreachable(Exception):
    """The endpoint failed; the message names the failure class first (``connection refused``,
    ``DNS lookup failed``, ``TLS error``, ``no complete answer within``, ``HTTP <code>``,
    ``answer too large``, ``redirect refused``, ``malformed reply``)."""

    def __init__(self, reason: str, timed_out: bool = False) -> None:
        super().__init__(reason)
        self.timed_out = timed_out


class _BudgetSpent(Exception):
    """The ensemble's overall time budget ran out."""


def _arm(sock: socket.socket, deadline: float) -> None:
    left = deadline - time.monotonic()
    if left <= 0:
        raise TimeoutError("the deadline passed")
    sock.settimeout(left)


class _DeadlineReader(io.RawIOBase):
    """The receiving side of a socket; every read ends by the deadline."""

    def __init__(self, sock: socket.socket, deadline: float) -> None:
        super().__init__()
        # The socket's own file object holds a reference that keeps the descriptor open after
        # urllib closes the connection object, until the response is closed.
        self._raw = sock.makefile("rb", buffering=0)
        self._sock = sock
        self._deadline = deadline

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int | None:
        _arm(self._sock, self._deadline)
        return self._raw.readinto(buffer)

    def close(self) -> None:
        if not self.closed:
            self._raw.close()
        super().close()


class _DeadlineSocket:
    """A connected socket as http.client uses it, whose sends and reads end by the deadline."""

    def __init__(self, sock: socket.socket, deadline: float) -> None:
        self._sock = sock
        self._deadline = deadline

    def sendall(self, data: bytes) -> None:
        _arm(self._sock, self._deadline)  # the socket timeout bounds the whole sendall
        self._sock.sendall(data)

    def makefile(self, mode: str = "rb", *args: Any, **kwargs: Any) -> io.BufferedReader:
        if mode != "rb":
            raise ValueError(f"a response is read in mode 'rb', not {mode!r}")
        return io.BufferedReader(_DeadlineReader(self._sock, self._deadline))

    def close(self) -> None:
        self._sock.close()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._sock, name)


class _DeadlineConnection:
    """Mixin for http.client connections: connecting, sending and reading end by ``deadline``."""

    def __init__(self, *args: Any, deadline: float, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._deadline = deadline

    def connect(self) -> None:
        left = self._deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("the deadline passed before connecting")
        self.timeout = left  # bounds the TCP connect and the TLS handshake
        super().connect()  # type: ignore[misc]
        self.sock = _DeadlineSocket(self.sock, self._deadline)  # type: ignore[has-type]


class _HTTPConnection(_DeadlineConnection, http.client.HTTPConnection):
    pass


class _HTTPSConnection(_DeadlineConnection, http.client.HTTPSConnection):
    pass


class _DeadlineHTTPHandler(urllib.request.HTTPHandler):
    def __init__(self, deadline: float) -> None:
        super().__init__()
        self._deadline = deadline

    def http_open(self, req: urllib.request.Request) -> http.client.HTTPResponse:
        return self.do_open(functools.partial(_HTTPConnection, deadline=self._deadline), req)


class _DeadlineHTTPSHandler(urllib.request.HTTPSHandler):
    def __init__(self, deadline: float) -> None:
        super().__init__()
        self._deadline = deadline

    def https_open(self, req: urllib.request.Request) -> http.client.HTTPResponse:
        return self.do_open(functools.partial(_HTTPSConnection, deadline=self._deadline), req,
                            context=getattr(self, "_context", None))


class _SameOriginRedirects(urllib.request.HTTPRedirectHandler):
    """Follows 307/308 redirects on the configured origin (method, body and headers kept);
    refuses every other redirect, so the credentials never leave that origin."""

    def __init__(self, origin: tuple[str, str, int | None]) -> None:
        super().__init__()
        self._origin = origin
        self._followed = 0

    def http_error_302(self, req: urllib.request.Request, fp: Any, code: int, msg: str,
                       headers: Any) -> Any:
        location = headers.get("Location") or headers.get("URI") or ""
        fp.close()
        try:
            target = urllib.parse.urlsplit(urllib.parse.urljoin(req.full_url, location))
            origin = _origin(target)
        except ValueError:
            raise _Unreachable(f"redirect refused: HTTP {code} to an unreadable location "
                               f"{_printable(location)!r}") from None
        if origin != self._origin:
            raise _Unreachable(f"redirect refused: the server redirected (HTTP {code}) to another "
                               f"origin, {_origin_text(origin)}; the credentials are not sent there")
        if code not in (307, 308):
            raise _Unreachable(f"redirect refused: HTTP {code} to {_printable(redact_url(target.path))}"
                               " would turn the POST into a GET; give --vlm-url the final URL")
        if self._followed >= MAX_REDIRECTS:
            raise _Unreachable(f"redirect refused: more than {MAX_REDIRECTS} redirects")
        self._followed += 1
        new = urllib.request.Request(_request_url(target), data=req.data, headers=dict(req.headers),
                                     method=req.get_method())
        return self.parent.open(new, timeout=req.timeout)

    http_error_301 = http_error_303 = http_error_307 = http_error_308 = http_error_302


def _too_large(cap: int, size: str) -> _Unreachable:
    return _Unreachable(f"answer too large: {size}, more than the {cap / 2**20:g} MiB accepted")


def _read_capped(resp: Any, cap: int) -> bytes:
    """The body of ``resp``, at most ``cap`` bytes, complete as announced.

    Raises:
        _Unreachable: Larger than ``cap``, or shorter than its Content-Length.
    """
    declared = getattr(resp, "length", None)  # http.client's Content-Length; None when chunked
    declared = declared if isinstance(declared, int) else None
    if declared is not None and declared > cap:
        raise _too_large(cap, f"{declared} bytes announced")
    data = bytearray()
    while len(data) <= cap:
        chunk = resp.read(min(READ_CHUNK_BYTES, cap + 1 - len(data)))
        if not chunk:
            break
        data += chunk
    if len(data) > cap:
        raise _too_large(cap, "the body goes on")
    if declared is not None and len(data) < declared:
        raise _Unreachable(f"malformed reply: the body ends after {len(data)} of the {declared} "
                           "bytes announced")
    return bytes(data)


def _error_message(doc: Any) -> str | None:
    """The ``error`` (or ``error.message``) text of an OpenAI-style error document."""
    err = doc.get("error") if isinstance(doc, dict) else None
    msg = err.get("message") if isinstance(err, dict) else err
    return _printable(msg.strip()) if isinstance(msg, str) and msg.strip() else None


def _http_status(e: urllib.error.HTTPError) -> str:
    """``HTTP <code> <reason>[: <server's error message>]`` of an error status."""
    detail = None
    try:
        body = _read_capped(e, MAX_ERROR_BODY_BYTES)
        detail = _error_message(parse_json(body.decode("utf-8", "replace")))
    except (_Unreachable, http.client.HTTPException, OSError, ValueError):
        pass  # the status alone makes the warning
    finally:
        e.close()
    text = f"HTTP {e.code} {_printable(e.reason)}".rstrip()
    return f"{text}: {detail}" if detail else text


def _network_problem(e: BaseException, deadline: float, timeout_s: float) -> _Unreachable:
    """The failure class of an exception raised while connecting, sending or reading."""
    reason: object = e.reason if isinstance(e, urllib.error.URLError) else e
    if isinstance(reason, TimeoutError) or time.monotonic() >= deadline:
        return _Unreachable(f"no complete answer within {timeout_s:g} s", timed_out=True)
    if isinstance(reason, ConnectionRefusedError):
        return _Unreachable("connection refused (is the server running on that port?)")
    if isinstance(reason, socket.gaierror):
        return _Unreachable(f"DNS lookup failed ({_printable(reason.strerror or reason)})")
    if isinstance(reason, ssl.SSLError):
        return _Unreachable(f"TLS error ({_printable(reason)})")
    if isinstance(reason, http.client.IncompleteRead):
        more = f", {reason.expected} more announced" if reason.expected is not None else ""
        return _Unreachable(f"malformed reply: the body ends early, after {len(reason.partial)} "
                            f"bytes{more}")
    if isinstance(reason, http.client.RemoteDisconnected):
        return _Unreachable("malformed reply: the server closed the connection without answering")
    if isinstance(reason, http.client.BadStatusLine):
        return _Unreachable(f"malformed reply: bad HTTP status line {str(reason.line)[:QUOTE_CHARS]!r}")
    if isinstance(reason, (http.client.HTTPException, ValueError)):
        return _Unreachable(f"malformed reply: {type(reason).__name__}: {_printable(reason)}")
    return _Unreachable(f"connection failed ({_printable(reason)})")


def _json_type(value: Any) -> str:
    if isinstance(value, bool):
        return "boolean"
    if isinstance(value, (int, float)):
        return "number"
    names = {dict: "JSON object", list: "JSON array", str: "string"}
    return names.get(type(value), type(value).__name__)


def _answer_text(body: bytes) -> str:
    """The assistant text of a chat-completions response body.

    Raises:
        _Unreachable: ``malformed reply``: not UTF-8, not JSON, or no text at
            ``choices[0].message.content`` (a string, null, or a list of strings and
            ``{"text": ...}`` parts).
    """
    try:
        doc = parse_json(body.decode("utf-8-sig"))
    except UnicodeDecodeError as e:
        raise _Unreachable(f"malformed reply: the body is not UTF-8 ({e.reason} at byte "
                           f"{e.start})") from None
    except ValueError as e:  # JsonProblem: not JSON, too deeply nested, or an unusable number
        text = _printable(e)
        why = text if text.startswith(("not valid JSON", "nested")) else f"unusable ({text})"
        raise _Unreachable(f"malformed reply: the body is {why}") from None
    choices = doc.get("choices") if isinstance(doc, dict) else None
    first = choices[0] if isinstance(choices, list) and choices else None
    message = first.get("message") if isinstance(first, dict) else None
    if not isinstance(message, dict):
        err = _error_message(doc)
        raise _Unreachable("malformed reply: not an OpenAI chat-completions response (no "
                           "choices[0].message)" + (f": {err}" if err else ""))
    content = message.get("content")
    if content is None:
        return ""
    if isinstance(content, str):
        return content
    if isinstance(content, list):  # some servers return content parts
        texts = []
        for part in content:
            text = part.get("text", "") if isinstance(part, dict) else part
            if not isinstance(text, str):
                raise _Unreachable("malformed reply: choices[0].message.content holds a part that is "
                                   f"a {_json_type(text)}, not text")
            texts.append(text)
        return "".join(texts)
    raise _Unreachable(f"malformed reply: choices[0].message.content is a {_json_type(content)}, "
                       "not text")


def _post(url: str, body: bytes, headers: dict[str, str], origin: tuple[str, str, int | None],
          deadline: float, timeout_s: float) -> str:
    """POST ``body`` and return the assistant text, everything done by ``deadline``.

    Raises:
        _Unreachable: Any failure, classified (see the class).
    """
    opener = urllib.request.build_opener(_DeadlineHTTPHandler(deadline),
                                         _DeadlineHTTPSHandler(deadline), _SameOriginRedirects(origin))
    req = urllib.request.Request(url, body, headers, method="POST")
    resp = None
    try:
        resp = opener.open(req, timeout=timeout_s)
        data = _read_capped(resp, MAX_RESPONSE_BYTES)
    except urllib.error.HTTPError as e:
        raise _Unreachable(_http_status(e)) from None
    # URLError (an OSError) wraps failures to connect and send; reading raises OSError and
    # http.client.HTTPException, and ValueError for a garbled chunk size.
    except (http.client.HTTPException, OSError, ValueError) as e:
        raise _network_problem(e, deadline, timeout_s) from None
    finally:
        if resp is not None:
            resp.close()
    return _answer_text(data)


class _Client:
    """One call's endpoint, credentials and time budget."""

    def __init__(self, options: VlmOptions) -> None:
        full = endpoint(options.url)
        self.shown = redact_url(full)
        parts = urllib.parse.urlsplit(full)
        self.url = _request_url(parts)
        self.origin = _origin(parts)
        self.timeout_s = float(options.timeout_s)
        self.headers = {"Content-Type": "application/json", "Accept": "application/json"}
        api_key = (os.environ.get(options.api_key_env) or "").strip()
        if api_key:
            if not re.fullmatch(r"[\x21-\x7e]+", api_key):
                raise _Unreachable(f"the API key in ${options.api_key_env} holds spaces, control or "
                                   "non-ASCII characters, which an HTTP header cannot carry")
            self.headers["Authorization"] = f"Bearer {api_key}"
        elif parts.username is not None or parts.password is not None:
            user = urllib.parse.unquote(parts.username or "")
            password = urllib.parse.unquote(parts.password or "")
            token = base64.b64encode(f"{user}:{password}".encode()).decode("ascii")
            self.headers["Authorization"] = f"Basic {token}"
        self.budget_s = self.timeout_s * (options.samples + SPARE_REQUESTS)
        self.end = time.monotonic() + self.budget_s

    def ask(self, payload: dict[str, Any]) -> str:
        """The assistant text for ``payload``.

        Raises:
            _Unreachable: The request failed.
            _BudgetSpent: The ensemble's budget ran out before or during the request.
        """
        now = time.monotonic()
        if now >= self.end:
            raise _BudgetSpent
        deadline = min(now + self.timeout_s, self.end)
        try:
            return _post(self.url, json.dumps(payload).encode(), self.headers, self.origin,
                         deadline, self.timeout_s)
        except _Unreachable as e:
            if e.timed_out and deadline == self.end:
                raise _BudgetSpent from None
            raise


def _rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(int(seed) % 2**64)  # numpy takes non-negative seeds only


def _data_url(image: np.ndarray) -> str:
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


# --------------------------------------------------------------------------- answers

_FENCE = re.compile(r"```(?:json|JSON)?\s*(.*?)```", re.DOTALL)


def _nested_deeper(value: Any, limit: int) -> bool:
    """Whether ``value`` nests lists and dicts deeper than ``limit`` levels."""
    stack = [(value, 1)]
    while stack:
        v, depth = stack.pop()
        if isinstance(v, dict):
            v = list(v.values())
        if isinstance(v, list):
            if depth > limit:
                return True
            stack.extend((child, depth + 1) for child in v)
    return False


def _json_values(text: str) -> Iterator[Any]:
    """Every JSON value that starts at a ``[`` or ``{`` of the answer, fenced blocks first.

    Only the first :data:`MAX_ANSWER_CHARS` characters and :data:`MAX_JSON_STARTS` starts
    are tried; values nested deeper than :data:`cast_sim.jsonfile.MAX_DEPTH` are skipped.
    """
    decoder = json.JSONDecoder()
    text = text[:MAX_ANSWER_CHARS]
    tried = 0
    for cand in [m.group(1) for m in _FENCE.finditer(text)] + [text]:
        for start in (i for i, ch in enumerate(cand) if ch in "[{"):
            if tried >= MAX_JSON_STARTS:
                return
            tried += 1
            try:
                value = decoder.raw_decode(cand, start)[0]
            except (ValueError, RecursionError):  # no JSON here, or nested past the recursion limit
                continue
            if not _nested_deeper(value, MAX_DEPTH):
                yield value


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
    Edge/Point contacts, become one ``contact`` (docs/method.md).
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


def _failure(prefix: str, shown: str, e: _Unreachable, fallback: str) -> str:
    return f"{prefix}: {shown} failed: {e}; {fallback}"


def _budget_problem(client: _Client, sample: int, samples: int) -> str:
    return (f"the ensemble's {client.budget_s:g} s budget ran out at sample {sample + 1} of "
            f"{samples}; later samples not counted")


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
    warn = Diagnostics(log, warnings).warn

    if scene.photo is None or scene.masks is None:
        warn("VLM relations skipped: the scene has no photo or masks; using the geometric graph")
        return (), warnings
    objects = [o for o in scene.objects if np.any(scene.masks == o.mask_id)]
    if len(objects) < 2:
        return (), warnings
    shown = redact_url(endpoint(options.url))
    try:
        client = _Client(options)
    except _Unreachable as e:
        warn(_failure("VLM relations", shown, e, "using the geometric graph"))
        return (), warnings
    rng = _rng(options.seed)
    answers: list[set[tuple[str, str, str]]] = []
    problems: list[str] = []
    for sample in range(options.samples):
        names_by_mark, messages = _marked_request(scene, objects, rng)
        try:
            items, text, spent = _ask_with_retry(client, options, messages)
        except _Unreachable as e:
            warn(_failure("VLM relations", shown, e, "using the geometric graph"))
            return (), warnings
        if spent:
            problems.append(_budget_problem(client, sample, options.samples))
            break
        if items is None:
            problems.append(f"sample {sample + 1}: unreadable answer after one retry "
                            f"({text[:80]!r}); not counted")
            continue
        answers.append(_directed_edges(items, names_by_mark, problems))
    for p in dict.fromkeys(problems):
        warn(f"VLM relations: {p}")
    if not answers:
        warn("VLM relations: no readable answer; using the geometric graph")
        return (), warnings
    return vote(answers), warnings


def _marked_request(
    scene: Scene, objects: list[Any], rng: np.random.Generator
) -> tuple[dict[int, str], list[dict[str, Any]]]:
    """One ensemble sample's request: the objects re-numbered at random and marked on the
    photo; returns (object name by mark number, the chat messages)."""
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
    return names_by_mark, messages


def _ask_with_retry(
    client: _Client, options: VlmOptions, messages: list[dict[str, Any]]
) -> tuple[Any, str, bool]:
    """Ask, and once more with :data:`RETRY_PROMPT` when the answer is no JSON list:
    ``(parsed items or None, the last answer's text, whether the time budget ran out)``.

    Raises:
        _Unreachable: The server cannot be reached or refuses.
    """
    items = None
    text = ""
    for attempt in range(2):
        payload = {"model": options.model, "messages": messages,
                   "temperature": options.temperature, "max_tokens": options.max_tokens}
        try:
            text = client.ask(payload)
        except _BudgetSpent:
            return items, text, True
        try:
            items = parse_answer(text)
            break
        except ValueError:
            if attempt == 0:
                messages = [*messages, {"role": "assistant", "content": text[:MAX_ANSWER_CHARS]},
                            {"role": "user", "content": RETRY_PROMPT}]
    return items, text, False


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
    warn = Diagnostics(log, warnings).warn

    ids = [int(i) for i in np.unique(masks) if i != 0]
    if not ids:
        return set(), warnings
    shown = redact_url(endpoint(options.url))
    try:
        client = _Client(options)
    except _Unreachable as e:
        warn(_failure("VLM detection filter", shown, e, "keeping every detection"))
        return set(ids), warnings
    rng = _rng(options.seed)
    votes: Counter[int] = Counter()
    answered = 0
    for sample in range(options.samples):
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
            text = client.ask(payload)
        except _BudgetSpent:
            warn(f"VLM detection filter: {_budget_problem(client, sample, options.samples)}")
            break
        except _Unreachable as e:
            warn(_failure("VLM detection filter", shown, e, "keeping every detection"))
            return set(ids), warnings
        try:
            named = {mask_by_mark[n] for n in parse_ids(text) if n in mask_by_mark}
        except ValueError:
            warn(f"VLM detection filter: sample {sample + 1} unreadable ({text[:80]!r}); not counted")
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
