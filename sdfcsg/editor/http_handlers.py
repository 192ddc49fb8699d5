"""The editor server's HTTP routes: the page, its static files, downloads and uploads of fit
target images (a part of :class:`.app.EditorApp`; each route checks the request first)."""

from __future__ import annotations

import io
import secrets

#: Largest uploaded target image (encoded bytes) and its largest side in pixels.
MAX_UPLOAD = 32 << 20
MAX_UPLOAD_SIDE = 4096
#: Uploads kept in memory (the oldest go first).
MAX_UPLOADS = 16

STATIC_FILES = {"index.html": "text/html; charset=utf-8", "editor.js": "text/javascript; charset=utf-8",
                "style.css": "text/css; charset=utf-8"}


class HttpHandlers:
    """The Starlette endpoints of :class:`.app.EditorApp` besides the websocket."""

    async def index(self, request):
        from starlette.responses import Response

        if (bad := self._refuse(request)) is not None:
            return bad
        r = Response(self.static["index.html"], media_type=STATIC_FILES["index.html"], headers={
            "Cache-Control": "no-store", "Referrer-Policy": "no-referrer", "X-Frame-Options": "DENY",
            # Connections to this server only; no other site may frame the page. (Scripts stay
            # unrestricted: test and benchmark drivers evaluate code in the page.)
            "Content-Security-Policy": "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; "
                                       "form-action 'none'"})
        r.set_cookie(self.cookie_name(), self.token, httponly=True, samesite="strict", path="/")
        return r

    async def favicon(self, request):
        from starlette.responses import Response

        return Response(status_code=204)  # no icon; saves a 404 in the console

    async def static_file(self, request):
        from starlette.responses import PlainTextResponse, Response

        if (bad := self._refuse(request)) is not None:
            return bad
        name = request.path_params["name"]
        if name not in self.static:
            return PlainTextResponse("not found", status_code=404)
        return Response(self.static[name], media_type=STATIC_FILES[name], headers={"Cache-Control": "no-store"})

    async def download(self, request):
        from starlette.responses import PlainTextResponse, Response

        if (bad := self._refuse(request)) is not None:
            return bad
        item = self.downloads.get(request.path_params["id"])
        if item is None:
            return PlainTextResponse("not found", status_code=404)
        data, name, media = item
        return Response(data, media_type=media, headers={"Content-Disposition": f'attachment; filename="{name}"'})

    async def upload(self, request):
        from starlette.responses import JSONResponse

        if (bad := self._refuse(request)) is not None:
            return bad
        size = request.headers.get("content-length")
        if size is not None and (not size.isdigit() or int(size) > MAX_UPLOAD):
            return JSONResponse({"error": f"upload too large (at most {MAX_UPLOAD >> 20} MiB)"}, status_code=413)
        chunks, total = [], 0
        async for chunk in request.stream():
            total += len(chunk)
            if total > MAX_UPLOAD:
                return JSONResponse({"error": f"upload too large (at most {MAX_UPLOAD >> 20} MiB)"}, status_code=413)
            chunks.append(chunk)
        try:
            img = _decode_image(b"".join(chunks))
        except ValueError as e:
            return JSONResponse({"error": str(e)}, status_code=400)
        uid = secrets.token_urlsafe(9)
        self.uploads[uid] = img
        while len(self.uploads) > MAX_UPLOADS:
            self.uploads.popitem(last=False)
        return JSONResponse({"id": uid, "width": int(img.shape[1]), "height": int(img.shape[0])})



def _decode_image(data: bytes):
    """An uploaded target image as HxWx3 linear float32 (Pillow decodes; sRGB is undone)."""
    import numpy as np
    from PIL import Image

    from sdfcsg.render import srgb_decode

    if not data:
        raise ValueError("upload: empty body")
    try:
        with Image.open(io.BytesIO(data)) as im:
            w, h = im.size
            if max(w, h) > MAX_UPLOAD_SIDE:
                raise ValueError(f"upload: image too large ({w}x{h}; at most {MAX_UPLOAD_SIDE} pixels a side)")
            rgb = np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0
    except ValueError:
        raise
    except Exception as e:  # noqa: BLE001  (Pillow raises many kinds for broken data)
        raise ValueError(f"upload: not an image Pillow can read ({type(e).__name__})") from None
    return srgb_decode(rgb).astype(np.float32)

