"""uvicorn's HTTP protocol with the limits that slow or greedy clients need.

uvicorn closes a connection that idles after a response (keep-alive timeout), but not
one that never completes a request: an idle new socket, headers sent a byte at a time,
or a body that trickles in would each hold a file descriptor for ever. Here every
request must arrive whole (head and body) within `client_timeout` of the connection
or of the previous response (else 408 and close), its head must fit `max_head` bytes
(else 431), and connections beyond `max_connections` are answered 503 and closed at
once, so a flood of held sockets cannot use up the process's file descriptors.
"""
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol


def guarded_protocol(client_timeout, max_head, max_connections):
    class GuardedProtocol(HttpToolsProtocol):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self._timer = None
            self._head = 0          # bytes received of the current request head; None: complete

        def _arm(self):
            self._disarm()
            self._timer = self.loop.call_later(client_timeout, self._too_slow)

        def _disarm(self):
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None

        def _refuse(self, status, phrase):
            self._disarm()
            if not self.transport.is_closing():
                self.transport.write(f"HTTP/1.1 {status} {phrase}\r\ncontent-length: 0\r\n"
                                     "connection: close\r\n\r\n".encode())
                self.transport.close()

        def _too_slow(self):
            self._timer = None
            if self.cycle is not None and self.cycle.response_started:
                self.transport.close()      # answered early (e.g. 413); the body still trickles
            else:
                self._refuse(408, "Request Timeout")

        def connection_made(self, transport):
            super().connection_made(transport)
            if len(self.connections) > max_connections:
                self._refuse(503, "Service Unavailable")
            else:
                self._arm()

        def connection_lost(self, exc):
            self._disarm()
            super().connection_lost(exc)

        def data_received(self, data):
            if self._head is not None:
                self._head += len(data)
            super().data_received(data)
            if self._head is not None and self._head > max_head:
                self._refuse(431, "Request Header Fields Too Large")

        def on_headers_complete(self):
            self._head = None
            super().on_headers_complete()

        def on_message_complete(self):
            self._disarm()
            super().on_message_complete()

        def on_response_complete(self):
            super().on_response_complete()
            self._head = 0
            if not self.transport.is_closing():
                self._arm()                 # the next request must come whole in time too

    return GuardedProtocol
