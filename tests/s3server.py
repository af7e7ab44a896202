"""A real S3 API on the loopback interface for the object-store tests: moto's server.

Started once per test session (per xdist worker) on 127.0.0.1 with port 0, the first time a test
asks for the `s3_server` fixture, and stopped when the session ends; nothing outside this
machine is reached. Each test gets its own bucket (`s3_bucket`) and an environment that points
the standard variables at the server (`AWS_ENDPOINT_URL`, `AWS_ALLOW_HTTP`, dummy keys), as a
user's cluster would have them for an S3-compatible server.
"""

from __future__ import annotations

import logging
import socket
import time
import uuid
from dataclasses import dataclass

CREDENTIALS = {  # moto accepts any keys; these are the documented dummies
    "AWS_ACCESS_KEY_ID": "testing",
    "AWS_SECRET_ACCESS_KEY": "testing",
    "AWS_REGION": "us-east-1",
    "AWS_DEFAULT_REGION": "us-east-1",
}


@dataclass
class S3Server:
    endpoint: str
    _server: object

    def env(self) -> dict[str, str]:
        return {"AWS_ENDPOINT_URL": self.endpoint, "AWS_ALLOW_HTTP": "true", **CREDENTIALS}

    def client(self):
        import boto3

        return boto3.client(
            "s3",
            endpoint_url=self.endpoint,
            aws_access_key_id=CREDENTIALS["AWS_ACCESS_KEY_ID"],
            aws_secret_access_key=CREDENTIALS["AWS_SECRET_ACCESS_KEY"],
            region_name=CREDENTIALS["AWS_REGION"],
        )

    def new_bucket(self) -> str:
        name = f"vidihand-{uuid.uuid4().hex[:12]}"
        self.client().create_bucket(Bucket=name)
        return name

    def stop(self) -> None:
        self._server.stop()


def start_server(ready_within_s: float = 20.0) -> S3Server:
    """Start moto's threaded server on 127.0.0.1, an OS-chosen port; return once it answers."""
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.WARNING)  # one line per request otherwise
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    deadline = time.monotonic() + ready_within_s
    while True:  # bounded: a server that never answers fails the session's first S3 test
        try:
            socket.create_connection((host, port), timeout=1).close()
            break
        except OSError:
            if time.monotonic() > deadline:
                server.stop()
                raise RuntimeError(f"moto's S3 server on {host}:{port} is silent after {ready_within_s} s") from None
            time.sleep(0.05)
    return S3Server(f"http://{host}:{port}", server)


# --------------------------------------------------------------------------- an endpoint that fails on cue


class EndpointProxy:
    """A forwarding proxy on 127.0.0.1 in front of the S3 server that counts every request by
    kind (`counts`: GET, ranged GET, LIST, HEAD, PUT, multipart part, POST, DELETE) and fails the
    requests whose path (`/bucket/key`, path-style as obstore sends it to a custom endpoint)
    contains one of the configured strings, as a real deployment fails them:

    - `deny`: 403 with S3's `AccessDenied` error body (a bucket policy, a key without rights);
    - `drop`: the connection is closed without an answer (a load balancer or node going away),
      so the client retries with backoff and then gives up.

    Everything else is forwarded unchanged. The rules are attributes a test may change while a
    CLI run in another process goes through the proxy (`AWS_ENDPOINT_URL=proxy.endpoint`).
    `failed` counts the requests each rule failed. `log` holds (kind, /bucket/key, body bytes) of
    every forwarded request, for tests that say which objects an item read and how much of them.
    Started and stopped by the test itself.
    """

    def __init__(self, upstream: str):
        import collections
        import http.client
        import threading
        from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
        from urllib.parse import urlsplit

        self.deny: list[str] = []
        self.drop: list[str] = []
        self.failed = {"deny": 0, "drop": 0}
        self.counts: collections.Counter = collections.Counter()
        self.log: list[tuple[str, str, int]] = []
        self._lock = threading.Lock()
        target = urlsplit(upstream)
        proxy = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # quiet: one line per request otherwise
                pass

            def _kind(self) -> str:
                query = self.path.partition("?")[2]
                if self.command == "GET" and "list-type=" in query:
                    return "LIST"
                if self.command == "GET" and self.headers.get("Range"):
                    return "ranged GET"
                if self.command == "PUT" and "partNumber=" in query:
                    return "multipart part"
                return self.command

            def _handle(self):
                with proxy._lock:
                    proxy.counts[self._kind()] += 1
                length = int(self.headers.get("Content-Length") or 0)
                body = self.rfile.read(length) if length else b""
                if any(s in self.path for s in proxy.drop):
                    proxy.failed["drop"] += 1
                    self.close_connection = True
                    self.connection.shutdown(2)  # no status line at all
                    return
                if any(s in self.path for s in proxy.deny):
                    proxy.failed["deny"] += 1
                    answer = (
                        b'<?xml version="1.0" encoding="UTF-8"?><Error><Code>AccessDenied</Code>'
                        b"<Message>Access Denied</Message></Error>"
                    )
                    self.send_response(403)
                    self.send_header("Content-Type", "application/xml")
                    self.send_header("Content-Length", str(len(answer)))
                    self.end_headers()
                    self.wfile.write(answer if self.command != "HEAD" else b"")
                    return
                conn = http.client.HTTPConnection(target.hostname, target.port, timeout=60)
                try:
                    headers = {k: v for k, v in self.headers.items() if k.lower() not in ("host", "connection")}
                    headers["Host"] = f"{target.hostname}:{target.port}"
                    conn.request(self.command, self.path, body=body, headers=headers)
                    reply = conn.getresponse()
                    data = reply.read()
                finally:
                    conn.close()
                with proxy._lock:
                    proxy.log.append((self._kind(), self.path.partition("?")[0], len(data)))
                self.send_response(reply.status, reply.reason)
                for key, value in reply.getheaders():
                    if key.lower() not in ("content-length", "transfer-encoding", "connection", "server", "date"):
                        self.send_header(key, value)
                # a HEAD's length is the object's, not that of the (empty) body
                length = reply.getheader("Content-Length") if self.command == "HEAD" else None
                self.send_header("Content-Length", length if length is not None else str(len(data)))
                self.end_headers()
                if self.command != "HEAD":
                    self.wfile.write(data)

            do_GET = do_PUT = do_POST = do_DELETE = do_HEAD = _handle

        self._server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._server.daemon_threads = True
        self.endpoint = f"http://127.0.0.1:{self._server.server_address[1]}"
        self._thread = threading.Thread(target=self._server.serve_forever, name="faulty-endpoint", daemon=True)
        self._thread.start()

    def env(self, server: S3Server) -> dict[str, str]:
        return {**server.env(), "AWS_ENDPOINT_URL": self.endpoint}

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()
