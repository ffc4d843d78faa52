"""A loopback stand-in for the Hugging Face Hub's file endpoint, for tests (no internet here).

Serves `/<repo>/resolve/<revision>/<file>` (HEAD and GET, with Range) from a folder the test
writes, with the headers huggingface_hub reads: X-Repo-Commit, ETag / X-Linked-Etag (the SHA-256 of
large files, as the Hub gives for LFS files) and X-Linked-Size. `stall_after` makes the first GET of
large files stop sending after that many bytes and hang (a stalled transfer, for cancelling);
`drop_after` makes it close the connection there instead (a network interruption); `ranges` records
every Range header received, so a test can see a download resume.
"""
from __future__ import annotations

import hashlib
import http.server
import threading
import time
from pathlib import Path

COMMIT = "0123456789abcdef0123456789abcdef01234567"


class FakeHub:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.ranges: list[str] = []
        self.stall_after: int | None = None
        self.drop_after: int | None = None
        self.wrong_sha: set[str] = set()
        self.gets = 0
        hub = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def _file(self) -> Path | None:
                parts = self.path.split("?")[0].strip("/").split("/")
                if len(parts) < 5 or parts[2] != "resolve":
                    return None
                path = hub.root / parts[0] / parts[1] / "/".join(parts[4:])
                return path if path.is_file() else None

            def _headers(self, path: Path, length: int, status: int = 200, extra: dict | None = None):
                data = path.read_bytes()
                sha = hashlib.sha256(data).hexdigest()
                if path.name in hub.wrong_sha:
                    sha = "0" * 64
                self.send_response(status)
                self.send_header("X-Repo-Commit", COMMIT)
                self.send_header("Content-Length", str(length))
                self.send_header("Accept-Ranges", "bytes")
                if path.suffix == ".safetensors":   # an LFS file: the Hub reports its SHA-256
                    self.send_header("X-Linked-Etag", f'"{sha}"')
                    self.send_header("X-Linked-Size", str(len(data)))
                    self.send_header("ETag", f'"{sha}"')
                else:
                    self.send_header("ETag", f'"{hashlib.sha1(data).hexdigest()}"')
                for key, value in (extra or {}).items():
                    self.send_header(key, value)
                self.end_headers()
                return data

            def _not_found(self) -> None:
                self.send_response(404)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def do_HEAD(self):
                path = self._file()
                if path is None:
                    return self._not_found()
                self._headers(path, path.stat().st_size)

            def do_GET(self):
                path = self._file()
                if path is None:
                    return self._not_found()
                size = path.stat().st_size
                start = 0
                header = self.headers.get("Range")
                if header:
                    hub.ranges.append(header)
                    start = int(header.split("=")[1].split("-")[0])
                status = 206 if start else 200
                extra = {"Content-Range": f"bytes {start}-{size - 1}/{size}"} if start else {}
                data = self._headers(path, size - start, status, extra)[start:]
                hub.gets += 1
                stall = hub.stall_after if path.suffix == ".safetensors" else None
                if stall is not None and start == 0:
                    hub.stall_after = None          # only the first download stalls
                    self.wfile.write(data[:stall])
                    self.wfile.flush()
                    time.sleep(60)                   # until the test kills the downloader
                    return
                drop = hub.drop_after if path.suffix == ".safetensors" else None
                if drop is not None and start == 0:
                    hub.drop_after = None
                    self.wfile.write(data[:drop])
                    self.wfile.flush()
                    self.close_connection = True
                    return
                for i in range(0, len(data), 1 << 16):
                    self.wfile.write(data[i:i + (1 << 16)])

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    @property
    def endpoint(self) -> str:
        return f"http://127.0.0.1:{self.server.server_address[1]}"

    def __enter__(self) -> "FakeHub":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.server.shutdown()
        self.server.server_close()


def write_checkpoint(root: Path, repo: str, size: int = 3 << 20) -> tuple[bytes, bytes]:
    """An official-layout snapshot (config.json + model.safetensors) of `size` bytes of tensor."""
    import json
    import struct
    folder = root / repo
    folder.mkdir(parents=True, exist_ok=True)
    config = json.dumps({"encoder": {"name": "vits"}}).encode()
    header = json.dumps({"w": {"dtype": "U8", "shape": [size], "data_offsets": [0, size]}}).encode()
    body = bytes((i * 7 + 3) % 251 for i in range(251)) * (size // 251 + 1)
    tensors = struct.pack("<Q", len(header)) + header + body[:size]
    (folder / "config.json").write_bytes(config)
    (folder / "model.safetensors").write_bytes(tensors)
    return config, tensors
