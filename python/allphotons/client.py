"""A client for a running ``allphotons serve`` (its HTTP JSON API, README "The daemon's API"),
in the standard library only: ``urllib`` for requests and a small parser for the server-sent
event stream (``GET /api/events``).

    c = Client("http://127.0.0.1:7878")            # token=... for a daemon started with one
    c.acquire(duration_s=5, wavelength_nm=628, power_percent=40)
    for snap in c.snapshots():                      # live reconstructions as they arrive
        print(snap["photons"], snap["mu_s_prime_per_mm"])
        if snap["photons"] > 1e5:
            break
    c.abort()                                       # emission off, run finalized
"""

import json
import time
import urllib.error
import urllib.request

import numpy as np

__all__ = ["Client", "ApiError"]

# The snapshot fields that are images (rows x columns) or curves, returned as float64 arrays.
_SNAPSHOT_ARRAYS = ("target", "time_averaged", "time_ps", "curve", "model_curve")


class ApiError(RuntimeError):
    """The daemon refused a request: ``status`` (the HTTP code), ``error`` (its message) and
    ``field`` (the request field at fault, or None), as the API's error bodies carry them."""

    def __init__(self, status, error, field=None, method="", path=""):
        super().__init__(f"{method} {path}: HTTP {status}: {error}" + (f" (field {field})" if field else ""))
        self.status = status
        self.error = error
        self.field = field


def _snapshot(doc):
    """A snapshot with its images and curves as NumPy arrays."""
    for key in _SNAPSHOT_ARRAYS:
        if isinstance(doc.get(key), list):
            doc[key] = np.asarray(doc[key], dtype=np.float64)
    return doc


def parse_sse(lines):
    """Server-sent events from an iterable of text lines: yields ``(event, data)`` with the
    ``data:`` lines joined by newlines (comments and keep-alives skipped)."""
    event, data = None, []
    for raw in lines:
        line = raw.rstrip("\r\n")
        if not line:
            if data:
                yield event or "message", "\n".join(data)
            event, data = None, []
            continue
        if line.startswith(":"):
            continue
        name, _, value = line.partition(":")
        if value.startswith(" "):
            value = value[1:]
        if name == "event":
            event = value
        elif name == "data":
            data.append(value)
    if data:
        yield event or "message", "\n".join(data)


class Client:
    """The daemon at ``url`` (``http://HOST:PORT``), with its bearer ``token`` when it has one.
    ``timeout`` (seconds) bounds each request and each wait for the next event."""

    def __init__(self, url="http://127.0.0.1:7878", token=None, timeout=30.0):
        self.url = url.rstrip("/")
        self.token = token
        self.timeout = timeout

    def _request(self, method, path, body=None, timeout=None):
        headers = {"Accept": "application/json"}
        data = None
        if body is not None or method == "POST":
            data = json.dumps({} if body is None else body).encode()
            # The daemon refuses a POST without this header (415).
            headers["Content-Type"] = "application/json"
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        req = urllib.request.Request(self.url + path, data=data, headers=headers, method=method)
        try:
            return urllib.request.urlopen(req, timeout=timeout or self.timeout)
        except urllib.error.HTTPError as e:
            text = e.read().decode("utf-8", "replace")
            try:
                doc = json.loads(text)
                error, field = doc.get("error", text), doc.get("field")
            except ValueError:
                error, field = text, None
            raise ApiError(e.code, error, field, method, path) from None

    def _json(self, method, path, body=None):
        with self._request(method, path, body) as r:
            return json.loads(r.read().decode())

    def status(self):
        """``GET /api/status``: devices, ``laser_emitting`` and ``laser``, the current (or
        last) acquisition, totals."""
        return self._json("GET", "/api/status")

    def acquire(self, duration_s, wavelength_nm, power_percent, **fields):
        """Starts an acquisition (``POST /api/acquisitions``); ``fields`` are the optional
        request fields (``photon_target``, ``until``, ``exposure_us``, ``mode``,
        ``photon_mode``). Returns ``run_id``, ``folder``, ``state``."""
        body = {"duration_s": duration_s, "wavelength_nm": wavelength_nm, "power_percent": power_percent}
        body.update(fields)
        return self._json("POST", "/api/acquisitions", body)

    def current(self):
        """``GET /api/acquisitions/current``: the current (or last) acquisition; None before
        the first."""
        try:
            return self._json("GET", "/api/acquisitions/current")
        except ApiError as e:
            if e.status == 404:
                return None
            raise

    def abort(self):
        """Aborts the running acquisition and returns once it has ended (emission off, run
        finalized): ``POST /api/acquisitions/current/abort``."""
        return self._json("POST", "/api/acquisitions/current/abort")

    def stop(self):
        """Stops whatever emits (``POST /api/stop``): the acquisition and the scan, emission off
        and read back."""
        return self._json("POST", "/api/stop")

    def snapshot(self):
        """The latest live reconstruction (``GET /api/snapshot``), arrays as NumPy; None before
        the first."""
        try:
            return _snapshot(self._json("GET", "/api/snapshot"))
        except ApiError as e:
            if e.status == 404:
                return None
            raise

    def runs(self):
        """``GET /api/runs``: the store's manifests (``runs``) and unreadable folders
        (``problems``)."""
        return self._json("GET", "/api/runs")

    def run(self, run_id):
        """``GET /api/runs/{id}``: one run's manifest."""
        return self._json("GET", f"/api/runs/{run_id}")

    def events(self):
        """Every server-sent event of ``GET /api/events`` as ``(name, document)``: ``status``,
        ``snapshot`` and ``scan``, the current values first. The generator holds the connection
        until it is closed (``break`` out of the loop)."""
        with self._request("GET", "/api/events") as r:
            lines = (raw.decode("utf-8") for raw in iter(r.readline, b""))
            for name, data in parse_sse(lines):
                yield name, json.loads(data)

    def snapshots(self, run_id=None, new_only=True, until_idle=True, timeout=None):
        """Live snapshots as a generator, each as ``GET /api/snapshot`` returns it (arrays as
        NumPy): ``run_id`` keeps only that run's; ``new_only`` skips the snapshot that was
        current before the call; ``until_idle`` ends the generator once the daemon reports no
        acquisition running after one had run; ``timeout`` (seconds) ends it after that long.
        """
        started = time.monotonic()
        seen_running = False
        first_snapshot = True
        current_run = None
        last_updates = None
        for name, doc in self.events():
            if timeout is not None and time.monotonic() - started > timeout:
                return
            if name == "status":
                acquiring = bool(doc.get("acquiring"))
                if acquiring and current_run is None:
                    current_run = (doc.get("acquisition") or {}).get("run_id")
                seen_running = seen_running or acquiring
                if until_idle and seen_running and not acquiring:
                    return
                continue
            if name != "snapshot":
                continue
            if first_snapshot:
                first_snapshot = False
                # The stream opens with the current snapshot, which may be a finished run's.
                if new_only and (current_run is None or doc.get("run_id") != current_run):
                    continue
            if run_id is not None and doc.get("run_id") != run_id:
                continue
            key = (doc.get("run_id"), doc.get("updates"))
            if key == last_updates:
                continue
            last_updates = key
            yield _snapshot(doc)
