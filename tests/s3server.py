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
