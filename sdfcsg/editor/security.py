"""The editor server's request checks: the random token of the run (query or cookie), the
``Host`` header (DNS rebinding) and the ``Origin`` header (a part of :class:`.app.EditorApp`)."""

from __future__ import annotations

import secrets

COOKIE = "sdfcsg_token"


class Security:
    """Checks of every request and websocket of :class:`.app.EditorApp` (it holds ``token``,
    ``host`` and ``port``)."""

    def host_ok(self, headers) -> bool:
        """The Host header names this server: a loopback name or the bound host, and the bound port."""
        host = headers.get("host", "")
        if not host or len(host) > 300:
            return False
        name, _, port = host.rpartition(":") if not host.endswith("]") else (host, "", "")
        if not name:
            name, port = port, ""
        name = name.strip("[]").lower()
        allowed = {"127.0.0.1", "localhost", "::1"}
        if self.host:
            allowed.add(self.host.strip("[]").lower())
        if name not in allowed and not (self.host in ("0.0.0.0", "::") and _is_ip(name)):
            # A name the page was not served under could be DNS-rebound to us; an address
            # literal cannot (and a wildcard bind is reached by this machine's addresses).
            return False
        if self.port is not None:
            return port == str(self.port) or (not port and self.port == 80)
        return True

    def token_ok(self, conn) -> bool:
        given = conn.query_params.get("token")
        if given is not None:
            return secrets.compare_digest(given.encode(), self.token.encode())
        for name, value in conn.cookies.items():
            if name.startswith(COOKIE) and secrets.compare_digest(value.encode(), self.token.encode()):
                return True
        return False

    def origin_ok(self, headers, required: bool) -> bool:
        origin = headers.get("origin")
        if origin is None:
            return not required
        return origin == f"http://{headers.get('host', '')}"

    def cookie_name(self) -> str:
        # Cookies are shared between ports of one host: one name per server keeps two editors apart.
        return f"{COOKIE}_{self.port}" if self.port else COOKIE

    def _refuse(self, request):
        from starlette.responses import PlainTextResponse

        if not self.host_ok(request.headers) or not self.token_ok(request) or not self.origin_ok(
                request.headers, required=False):
            return PlainTextResponse("forbidden", status_code=403)
        return None


def _is_ip(name: str) -> bool:
    import ipaddress

    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True
