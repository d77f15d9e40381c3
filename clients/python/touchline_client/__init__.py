"""Client of the touchline dataset service.

Only the standard library, pyarrow and numpy are needed; torch is imported by
``touchline_client.torch`` alone.
"""

from __future__ import annotations

import http.client
import json
import os
import select
import socket
import time
import urllib.error
import urllib.parse
import urllib.request
from typing import Any, Dict, Iterator, Optional

import numpy as np
import pyarrow as pa
import pyarrow.ipc

__all__ = ["Client", "ServiceError", "to_numpy"]

ARROW_STREAM = "application/vnd.apache.arrow.stream"


class ServiceError(RuntimeError):
    """The server answered an error status: ``status`` and its one-sentence ``message``."""

    def __init__(self, status: int, message: str):
        super().__init__(f"{status}: {message}")
        self.status = status
        self.message = message


def _raise_for(error: urllib.error.HTTPError) -> None:
    body = error.read().decode("utf-8", "replace")
    try:
        message = json.loads(body)["error"]
    except (ValueError, KeyError, TypeError):
        message = body
    raise ServiceError(error.code, message) from None


class Client:
    """One server, one bearer token."""

    def __init__(self, base_url: str, token: str, timeout: float = 300.0):
        self.base_url = base_url.rstrip("/")
        self.token = token
        self.timeout = timeout

    def _request(self, method: str, path: str, body: Optional[bytes] = None,
                 headers: Optional[Dict[str, str]] = None, query: Optional[Dict[str, Any]] = None):
        url = self.base_url + path
        if query:
            url += "?" + urllib.parse.urlencode({k: v for k, v in query.items() if v is not None})
        request = urllib.request.Request(url, data=body, method=method)
        request.add_header("Authorization", f"Bearer {self.token}")
        for key, value in (headers or {}).items():
            request.add_header(key, value)
        try:
            return urllib.request.urlopen(request, timeout=self.timeout)
        except urllib.error.HTTPError as error:
            _raise_for(error)

    def _json(self, method: str, path: str, **kwargs) -> Any:
        with self._request(method, path, **kwargs) as response:
            return json.load(response)

    # -- uploads and jobs ------------------------------------------------------------------

    def upload(self, path: str, system: Optional[str] = None, operator: Optional[str] = None) -> Dict[str, Any]:
        """Uploads a recording (MCAP file, or zip/tar of a dataset folder) in one request,
        streamed from disk. ``operator`` names who collected it (default: the token's name,
        where the recording names no one). Returns ``{"upload", "job", "duplicate"}``."""
        size = os.path.getsize(path)
        fields = {"filename": os.path.basename(path), "system": system, "operator": operator}
        query = urllib.parse.urlencode({k: v for k, v in fields.items() if v is not None})
        with open(path, "rb") as file:
            return self._send_body("POST", f"/v1/uploads?{query}", file, size)

    def _send_body(self, method: str, path: str, file, size: int) -> Dict[str, Any]:
        """Sends a large body with ``Expect: 100-continue`` (RFC 9110, 10.1.1): a refusal
        (a reader's token, a bad query) arrives before any byte of the body is sent, instead
        of the server closing the connection under a body it will not read."""
        url = urllib.parse.urlsplit(self.base_url + path)
        connection_class = http.client.HTTPSConnection if url.scheme == "https" else http.client.HTTPConnection
        conn = connection_class(url.hostname, url.port, timeout=self.timeout)
        try:
            conn.putrequest(method, url.path + (f"?{url.query}" if url.query else ""))
            for key, value in {"Authorization": f"Bearer {self.token}", "Content-Type": "application/octet-stream",
                               "Content-Length": str(size), "Expect": "100-continue"}.items():
                conn.putheader(key, value)
            conn.endheaders()
            # The server answers at once: 100 Continue, or the final status of a refusal. One
            # that ignores Expect says nothing: send the body after a moment anyway.
            readable, _, _ = select.select([conn.sock], [], [], 5.0)
            go_on = True
            if readable:
                head = conn.sock.recv(64, socket.MSG_PEEK)
                if head.startswith(b"HTTP/1.1 100") or head.startswith(b"HTTP/1.0 100"):
                    # Consume the interim response (status line and its empty header block).
                    buffered = b""
                    while not buffered.endswith(b"\r\n\r\n"):
                        buffered += conn.sock.recv(1)
                else:
                    go_on = False
            if go_on:
                while True:
                    chunk = file.read(1 << 20)
                    if not chunk:
                        break
                    conn.send(chunk)
            response = conn.getresponse()
            body = response.read()
            if response.status >= 400:
                try:
                    message = json.loads(body)["error"]
                except (ValueError, KeyError, TypeError):
                    message = body.decode("utf-8", "replace")
                raise ServiceError(response.status, message)
            return json.loads(body)
        finally:
            conn.close()

    def job(self, job_id: str) -> Dict[str, Any]:
        return self._json("GET", f"/v1/jobs/{job_id}")

    def wait(self, job_id: str, timeout: float = 3600.0, poll: float = 0.2) -> Dict[str, Any]:
        """Waits until the job is over; returns it (``state`` is ``succeeded`` or ``failed``)."""
        deadline = time.monotonic() + timeout
        while True:
            job = self.job(job_id)
            if job["state"] in ("succeeded", "failed"):
                return job
            if time.monotonic() > deadline:
                raise TimeoutError(f"job {job_id} is still {job['state']} after {timeout} s")
            time.sleep(poll)

    def episodes(self, **filters) -> Dict[str, Any]:
        """``GET /v1/episodes`` with filters (system, task, valid, version, offset, limit)."""
        return self._json("GET", "/v1/episodes", query=filters)

    # -- batches ---------------------------------------------------------------------------

    def batch_stream(self, spec: Dict[str, Any], *, version: Optional[int] = None, epoch: int = 0,
                     rank: int = 0, world_size: int = 1, start_batch: int = 0,
                     limit: Optional[int] = None) -> pa.ipc.RecordBatchStreamReader:
        """The Arrow IPC stream of ``POST /v1/batches`` for a pair spec (the JSON of
        ``touchline pairs --spec``) and a cursor, read as it arrives."""
        body = dict(spec)
        body.update({"epoch": epoch, "rank": rank, "world_size": world_size, "start_batch": start_batch})
        if version is not None:
            body["version"] = version
        if limit is not None:
            body["limit"] = limit
        response = self._request("POST", "/v1/batches", body=json.dumps(body).encode(),
                                 headers={"Content-Type": "application/json", "Accept": ARROW_STREAM})
        return pa.ipc.open_stream(response)

    def shard_batches(self, spec: Dict[str, Any], *, version: Optional[int] = None, epoch: int = 0,
                      rank: int = 0, world_size: int = 1) -> int:
        """Batches in one rank's shard of an epoch (the ``x-touchline-shard-batches`` header
        of an answer asked for none of them): what a learning-rate schedule is made for."""
        body = dict(spec)
        body.update({"epoch": epoch, "rank": rank, "world_size": world_size, "limit": 0})
        if version is not None:
            body["version"] = version
        with self._request("POST", "/v1/batches", body=json.dumps(body).encode(),
                           headers={"Content-Type": "application/json", "Accept": ARROW_STREAM}) as response:
            response.read()
            return int(response.headers["x-touchline-shard-batches"])

    def batches(self, spec: Dict[str, Any], **cursor) -> Iterator[pa.RecordBatch]:
        """The batches of ``batch_stream``, one ``pyarrow.RecordBatch`` at a time."""
        reader = self.batch_stream(spec, **cursor)
        for batch in reader:
            yield batch


def _shape(field: pa.Field):
    metadata = field.metadata or {}
    raw = metadata.get(b"shape")
    return json.loads(raw) if raw else None


def to_numpy(batch: pa.RecordBatch) -> Dict[str, np.ndarray]:
    """Each column as a numpy array of shape ``[rows] + shape`` (the field's ``shape``
    metadata), without copying where Arrow's layout allows (numeric columns without
    nulls); bit-packed booleans and nullable columns are copied (nulls become 0 / NaN)."""
    out: Dict[str, np.ndarray] = {}
    for field, column in zip(batch.schema, batch.columns):
        shape = _shape(field)
        if pa.types.is_fixed_size_list(column.type):
            values = column.values  # keeps null slots, so rows stay aligned
            if pa.types.is_boolean(values.type):
                array = values.to_numpy(zero_copy_only=False)
            elif values.null_count == 0:
                array = values.to_numpy(zero_copy_only=True)
            else:
                array = values.to_numpy(zero_copy_only=False)
            out[field.name] = array.reshape([len(column)] + (shape or [column.type.list_size]))
        elif pa.types.is_string(column.type) or pa.types.is_large_string(column.type):
            out[field.name] = np.asarray(column.to_pylist(), dtype=object)
        elif column.null_count == 0 and not pa.types.is_boolean(column.type):
            out[field.name] = column.to_numpy(zero_copy_only=True)
        else:
            out[field.name] = column.to_numpy(zero_copy_only=False)
    return out
