"""A local HTTP server for download timeouts: every file announces 10 kB, then its URL's mode decides.

    /trickle/<name>: one byte every 20 ms (never stalls, never finishes in time)
    /stall/<name>:   100 bytes, then silence

Used by tests/test_d4rl.py and tests/bad_inputs.py (the sweep).
"""
from __future__ import annotations

import http.server
import threading


class TrickleServer:
    def __init__(self):
        stop = self.stop = threading.Event()

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):
                self.send_response(200)
                self.send_header("Content-Length", "10000")
                self.end_headers()
                try:
                    if self.path.startswith("/stall/"):
                        self.wfile.write(b"x" * 100)
                        self.wfile.flush()
                        stop.wait(10)
                    else:
                        while not stop.is_set():
                            self.wfile.write(b"x")
                            self.wfile.flush()
                            stop.wait(0.02)
                except OSError:  # the client gave up
                    pass

            def log_message(self, *args):
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def url(self, mode: str, filename: str) -> str:
        return f"http://127.0.0.1:{self.server.server_address[1]}/{mode}/{filename}"

    def close(self) -> None:
        self.stop.set()
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(5)
