"""tools/serving.py: a local service counts as ready only while its own process runs."""

from __future__ import annotations

import subprocess
import sys
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer

from tools.serving import wait_ready


class _Ready(BaseHTTPRequestHandler):
    def do_GET(self) -> None:
        self.send_response(200)
        self.end_headers()

    def log_message(self, *args: object) -> None:
        pass


def test_another_service_on_the_port_does_not_make_a_dead_one_ready() -> None:
    # free_port frees the port before the service binds it: another may take it first,
    # answer /readyz, and the service, failing to bind, ends
    other = HTTPServer(("127.0.0.1", 0), _Ready)
    threading.Thread(target=other.serve_forever, daemon=True).start()
    url = f"http://127.0.0.1:{other.server_address[1]}"
    try:
        dead = subprocess.Popen([sys.executable, "-c", "import sys; sys.exit(1)"])
        dead.wait()
        assert not wait_ready(url, dead, timeout_s=5)
        alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
        try:
            assert wait_ready(url, alive, timeout_s=5)
        finally:
            alive.kill()
            alive.wait()
    finally:
        other.shutdown()
        other.server_close()
