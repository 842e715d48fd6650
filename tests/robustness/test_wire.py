"""Bad HTTP on the wire, against a real uvicorn server: lying Content-Lengths, broken chunking,
garbage, clients that hang up mid-body. None may get a 5xx or be logged as a server bug, and
the server answers the next good request exactly as before. (HTTP that uvicorn's parser refuses
never reaches the app: those get uvicorn's plain-text 400, not problem+json.)"""

from __future__ import annotations

import json
import re
import socket
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.domain.study import SPEC_STUDY

from .support import Server, record

BODY = json.dumps({"dh": SPEC_STUDY.nominal_dh().tolist()}).encode()
HEAD = b"POST /v1/predict HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"


def _exchange(port: int, data: bytes, *, responses: int | None = None) -> bytes:
    """Send ``data`` on a fresh connection and read what comes back: until the server closes
    (after we close our side), or, given ``responses``, until that many have arrived."""
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(data)
        if responses is None:
            sock.shutdown(socket.SHUT_WR)
        out = b""
        while responses is None or len(_statuses(out)) < responses or not out.endswith(b"}"):
            chunk = sock.recv(65536)
            if not chunk:
                break
            out += chunk
        return out


def _statuses(reply: bytes) -> list[int]:
    """The status of every response in ``reply`` (pipelined requests give several)."""
    return [int(status) for status in re.findall(rb"HTTP/1\.[01] (\d{3})", reply)]


HANDWRITTEN: dict[str, bytes] = {
    "Content-Length beyond the body, then hang up": HEAD + b"Content-Length: %d\r\n\r\n" % (len(BODY) + 100) + BODY,
    "Content-Length short of the body": HEAD + b"Content-Length: %d\r\n\r\n" % (len(BODY) - 100) + BODY,
    "Content-Length not a number": HEAD + b"Content-Length: abc\r\n\r\n" + BODY,
    "Content-Length negative": HEAD + b"Content-Length: -5\r\n\r\n" + BODY,
    "Content-Length of 10^23": HEAD + b"Content-Length: 99999999999999999999999\r\n\r\n" + BODY,
    "Content-Length twice, different": HEAD + b"Content-Length: 5\r\nContent-Length: %d\r\n\r\n" % len(BODY) + BODY,
    "Content-Length and chunked": HEAD + b"Content-Length: 10\r\nTransfer-Encoding: chunked\r\n\r\n" + BODY,
    "chunk size not hex": HEAD + b"Transfer-Encoding: chunked\r\n\r\nzz\r\n" + BODY + b"\r\n0\r\n\r\n",
    "chunk longer than declared": HEAD + b"Transfer-Encoding: chunked\r\n\r\n10\r\n" + BODY + b"\r\n0\r\n\r\n",
    "chunked, no last chunk, hang up": HEAD + b"Transfer-Encoding: chunked\r\n\r\n%x\r\n" % len(BODY) + BODY + b"\r\n",
    "headers cut short": HEAD[:30],
    "TLS hello on the plain port": b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03" + b"\x00" * 64,
    "bytes that are not HTTP": b"\x00\xff" * 100 + b"\r\n\r\n",
    "non-UTF-8 path": b"POST /v1/\xff\xfe HTTP/1.1\r\nHost: x\r\n\r\n",
    "unknown method": b"BREW /v1/predict HTTP/1.1\r\nHost: x\r\nContent-Length: 0\r\n\r\n",
    "HTTP/2 preface": b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n",
    "header without a colon": HEAD + b"NoColonHere\r\nContent-Length: %d\r\n\r\n" % len(BODY) + BODY,
    "NUL in a header value": HEAD + b"X-A: a\x00b\r\nContent-Length: %d\r\n\r\n" % len(BODY) + BODY,
    "NPY header, then hang up": b"POST /v1/predict/batch HTTP/1.1\r\nHost: x\r\nContent-Type: application/x-npy\r\n"
    b"Content-Length: 100000\r\n\r\n\x93NUMPY\x01\x00v\x00{'descr': '<f8', 'fortran_order': False, 'shape': (50, 10, 15), }",
}  # fmt: skip
VALID: dict[str, bytes] = {
    "chunked body": HEAD + b"Transfer-Encoding: chunked\r\n\r\n%x\r\n" % len(BODY) + BODY + b"\r\n0\r\n\r\n",
    "HTTP/1.0 without Host": b"POST /v1/predict HTTP/1.0\r\nContent-Type: application/json\r\n"
    b"Content-Length: %d\r\n\r\n" % len(BODY) + BODY,
    "three pipelined requests": (HEAD + b"Content-Length: %d\r\n\r\n" % len(BODY) + BODY) * 3,
    # uvicorn (httptools) sets no limit on header size or count: a proxy in front should.
    "200 kB header": HEAD
    + b"X-Big: "
    + b"a" * 200_000
    + b"\r\nContent-Length: %d\r\n\r\n" % len(BODY)
    + BODY,
    "5,000 headers": HEAD
    + b"".join(b"X-H%d: v\r\n" % i for i in range(5000))
    + b"Content-Length: %d\r\n\r\n" % len(BODY)
    + BODY,
}


@pytest.fixture(scope="module")
def server(default_store: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with Server(tmp_path_factory.mktemp("wire"), default_store, ATGP_LOG_LEVEL="info") as srv:
        srv.wait_ready()
        yield srv


@pytest.fixture(scope="module")
def reference(server: Server) -> bytes:
    return httpx.post(
        server.base + "/v1/predict", content=BODY, headers={"Content-Type": "application/json"}
    ).content


def _still_good(server: Server, reference: bytes) -> None:
    response = httpx.post(
        server.base + "/v1/predict", content=BODY, headers={"Content-Type": "application/json"}
    )
    assert response.status_code == 200 and response.content == reference


@pytest.mark.slow
@pytest.mark.parametrize("name", list(HANDWRITTEN))
def test_bad_http_is_refused_without_a_5xx(server: Server, reference: bytes, name: str) -> None:
    statuses = _statuses(_exchange(server.port, HANDWRITTEN[name]))
    record("raw HTTP on the wire (handwritten)", statuses[0] if statuses else "closed")
    assert all(400 <= s < 500 for s in statuses), statuses  # or no answer at all
    _still_good(server, reference)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(VALID))
def test_odd_but_valid_http_is_served(server: Server, reference: bytes, name: str) -> None:
    expected = VALID[name].count(b"POST ")
    reply = _exchange(server.port, VALID[name], responses=expected)
    statuses = _statuses(reply)
    record("raw HTTP on the wire (handwritten)", statuses[0] if statuses else "closed")
    assert statuses == [200] * expected, reply[:300]
    _still_good(server, reference)


header_bytes = st.binary(min_size=0, max_size=40)


@pytest.mark.slow
@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None)
@given(
    method=st.sampled_from([b"POST", b"GET", b"post", b"P\x00ST", b""]),
    path=st.sampled_from([b"/v1/predict", b"/v1/predict/batch", b"/v2/models/default/infer", b"*", b""])
    | header_bytes,
    version=st.sampled_from([b"HTTP/1.1", b"HTTP/1.0", b"HTTP/9.9", b"HTTP/1.1 x", b""]),
    headers=st.lists(st.tuples(header_bytes, header_bytes), max_size=4),
    length=st.sampled_from([None, b"0", b"5", b"%d" % len(BODY), b"-1", b"1e3", b" 7 "]),
    body=st.sampled_from([BODY, BODY[:50], b"", b"{}"]) | st.binary(max_size=200),
)
def test_generated_http_never_gets_a_5xx(
    server: Server,
    reference: bytes,
    method: bytes,
    path: bytes,
    version: bytes,
    headers: list[tuple[bytes, bytes]],
    length: bytes | None,
    body: bytes,
) -> None:
    lines = [b" ".join(p for p in (method, path, version) if p), b"Host: 127.0.0.1"]
    lines += [name + b": " + value for name, value in headers]
    if length is not None:
        lines.append(b"Content-Length: " + length)
    statuses = _statuses(_exchange(server.port, b"\r\n".join(lines) + b"\r\n\r\n" + body))
    record("raw HTTP on the wire (generated)", statuses[0] if statuses else "closed")
    assert all(s < 500 for s in statuses), statuses
    _still_good(server, reference)


@pytest.mark.slow
def test_nothing_was_logged_as_a_server_error(server: Server, reference: bytes) -> None:
    """After every case above (this runs last in the module): no 5xx counted, no bug logged."""
    _still_good(server, reference)
    metrics = httpx.get(server.base + "/metrics").text
    assert not [line for line in metrics.splitlines() if 'status="5' in line]
    bugs = [
        e
        for e in server.log_entries()
        if e.get("msg") in ("unhandled error", "Exception in ASGI application\n")
    ]
    assert not bugs, bugs[:2]
