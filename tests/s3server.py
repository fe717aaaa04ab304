"""A real S3-speaking server on 127.0.0.1 for the object-storage tests (moto's server mode over HTTP)."""

from __future__ import annotations

import logging

import pytest

from helpers import free_port

BUCKET = "metagrasp-test"


@pytest.fixture(scope="module")
def s3_server():
    """``http://127.0.0.1:PORT`` of a moto S3 server running for the module (skipped where moto is absent)."""
    server_mod = pytest.importorskip("moto.server")
    pytest.importorskip("s3fs")
    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one line per request otherwise
    server = server_mod.ThreadedMotoServer(ip_address="127.0.0.1", port=free_port(), verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    yield f"http://{host}:{port}"
    server.stop()


@pytest.fixture
def s3(s3_server, monkeypatch):
    """The environment pointed at the module's server (for this process and the CLI children it starts),
    with a fresh bucket: returns ``s3://BUCKET``."""
    monkeypatch.setenv("AWS_ENDPOINT_URL", s3_server)
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
    monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
    for name in ("AWS_ENDPOINT_URL_S3", "AWS_PROFILE", "FSSPEC_S3_ENDPOINT_URL"):
        monkeypatch.delenv(name, raising=False)
    from mgdata.files.remote import filesystem

    fs, _ = filesystem(f"s3://{BUCKET}")
    if fs.exists(BUCKET):
        fs.rm(BUCKET, recursive=True)
    fs.mkdir(BUCKET)
    fs.invalidate_cache()
    return f"s3://{BUCKET}"
