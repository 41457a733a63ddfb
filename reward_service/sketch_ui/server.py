"""HTTP side of the reward-sketch UI: a JSON API over NES and the page's static files.

    api = SketchApi(NesClient(session, Keys("default")), SketchUiConfig(port=8765))
    with SketchServer(api) as server:        # serving on a thread from here on
        print(server.url)
        stop.wait()

The server binds 127.0.0.1 only and reaches NES only through `wire.nes.NesClient` (read-only SQL,
episode fetch, record). Endpoints (all answers JSON unless noted; errors are `{"error": "..."}` with a
4xx/5xx status, and no request can take the server down):

    GET  /                                 the page (static/index.html; /static/<file> for the rest)
    GET  /api/config                       defaults: task, annotator, filter, success threshold
    GET  /api/tasks                        tasks to offer: distinct tasks in episodes + the cage tasks
    GET  /api/counts                       sketches and sketched episodes per task
    GET  /api/queue?task=T[&filter=SQL][&limit=N]   the work queue (see `queue`)
    GET  /api/episodes/<id>                one episode: metadata, cameras, earlier sketches
    GET  /api/episodes/<id>/frames?camera=C  every frame of one camera: raw RGB bytes, uint8 C-order
                                           (T, H, W, 3); the shape is in the X-Frame-Shape header
    POST /api/sketches                     {"episode_id", "task", "annotator", "values": [T floats in
                                           [0, 1]], "sketch_id"?} -> {"status": "stored"|"duplicate"}
"""

from __future__ import annotations

import json
import logging
import math
import re
import socket
import threading
import uuid
import zlib
from collections import OrderedDict
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np

from wire.episode_file import EpisodeData
from wire.errors import WireError
from wire.messages import EPISODE_ID_RE, IDENTIFIER_RE, RewardSketch
from wire.nes import NesClient, NesError

log = logging.getLogger(__name__)

CAGE_TASKS = ("lift_green", "stack_green_on_red", "lift_cloth", "reach")
SUCCESS_THRESHOLD = 0.85  # tau_s of Sec. II-D: values above it mark "goal achieved" (the green band)
HOST = "127.0.0.1"  # never another interface: the page can write to NES
STATIC_DIR = Path(__file__).parent / "static"
STATIC_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                ".css": "text/css; charset=utf-8", ".png": "image/png"}
MAX_BODY_BYTES = 16 * 1024 * 1024  # a sketch of 1,000,001 steps as JSON floats stays well under this
MAX_FILTER_CHARS = 4000

# The default work queue: complete episodes with no sketch for the task yet. `?` = the task.
DEFAULT_WHERE = ("complete AND NOT EXISTS (SELECT 1 FROM reward_sketches "
                 "WHERE reward_sketches.episode_id = episodes.episode_id AND reward_sketches.task = ?)")
# The task's demonstrations first, then agent and intervention episodes, then the rest. `?` = the task.
QUEUE_ORDER = ("CASE WHEN episode_type IN ('teleoperation', 'scripted') AND task = ? THEN 0 "
               "WHEN episode_type IN ('agent', 'intervention') THEN 1 ELSE 2 END, start_time_ns, episode_id")
QUEUE_COLUMNS = ("episode_id, task, episode_type, policy_name, num_steps, env_success, start_time_ns, "
                 "(SELECT count(*) FROM reward_sketches WHERE reward_sketches.episode_id = episodes.episode_id "
                 "AND reward_sketches.task = ?) AS sketches")
FULL_QUERY_RE = re.compile(r"^\s*(SELECT|WITH)\b", re.IGNORECASE)


class ApiError(Exception):
    """A request the API refuses: the status and a message for the person at the page."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


@dataclass(frozen=True)
class SketchUiConfig:
    port: int = 8765
    """TCP port on 127.0.0.1; 0 picks any free one (tests)."""
    task: str | None = None
    """Task preselected on the page (None: the first offered)."""
    annotator: str | None = None
    """Annotator name preselected on the page (the page remembers the last one used)."""
    filter: str | None = None
    """Default queue filter: a WHERE clause over `episodes`, or a whole SELECT returning episode_id."""
    queue_limit: int = 200
    """Most episodes one queue request returns."""
    cached_episodes: int = 4
    """Fetched episodes kept in memory (one cage episode with three cameras is ~10 MB)."""
    request_timeout_s: float = 10.0
    """Longest a client may take to send one request (its line, headers and body), or stay idle
    between requests; then its connection is answered 408 or closed, and its thread freed."""
    max_body_bytes: int = MAX_BODY_BYTES
    """Largest POST body accepted; a larger Content-Length is refused (413) before any of it is read."""

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError("port must be in [0, 65535]")
        for name in ("task", "annotator"):
            value = getattr(self, name)
            if value is not None and not IDENTIFIER_RE.match(value):
                raise ValueError(f"{name} must be 1-64 characters of [A-Za-z0-9_.-], got {value!r}")
        if self.filter is not None and not 0 < len(self.filter.strip()) <= MAX_FILTER_CHARS:
            raise ValueError(f"filter must be 1-{MAX_FILTER_CHARS} characters")
        if not 1 <= self.queue_limit <= 10_000 or self.cached_episodes < 1:
            raise ValueError("queue_limit must be in [1, 10000] and cached_episodes >= 1")
        if not 0 < self.request_timeout_s <= 3600:
            raise ValueError("request_timeout_s must be in (0, 3600]")
        if not 1024 <= self.max_body_bytes <= 1 << 30:
            raise ValueError("max_body_bytes must be in [1024, 2^30]")


def _nes_failure(e: NesError, what: str) -> ApiError:
    """Storage unreachable -> 503; storage refused the request (bad SQL, ...) -> 400."""
    reason = str(e)
    if reason.startswith("no storage answered"):
        return ApiError(HTTPStatus.SERVICE_UNAVAILABLE, f"storage unreachable: {reason}")
    return ApiError(HTTPStatus.BAD_REQUEST, f"{what}: {reason}")


def _task(value: object) -> str:
    if not isinstance(value, str) or not IDENTIFIER_RE.match(value):
        raise ApiError(HTTPStatus.BAD_REQUEST, f"task must be 1-64 characters of [A-Za-z0-9_.-], got {value!r}")
    return value


def _episode_id(value: object) -> str:
    if not isinstance(value, str) or not EPISODE_ID_RE.match(value):
        raise ApiError(HTTPStatus.BAD_REQUEST, f"episode_id must be 32 lowercase hex digits, got {value!r}"[:300])
    return value


def parse_values(values: object) -> np.ndarray:
    """A JSON list of per-step numbers in [0, 1] as float32 (T,), or ApiError naming the first bad one."""
    if not isinstance(values, list) or not values:
        raise ApiError(HTTPStatus.BAD_REQUEST, "values must be a non-empty list of numbers in [0, 1]")
    for i, v in enumerate(values):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0 <= v <= 1:
            raise ApiError(HTTPStatus.BAD_REQUEST, f"values[{i}] must be a number in [0, 1], got {v!r}"[:300])
    return np.asarray(values, dtype=np.float32).clip(0.0, 1.0)  # float32 rounding may not leave [0, 1]


class SketchApi:
    """What the page asks for, answered through NES. Methods return JSON-able dicts or raise ApiError."""

    def __init__(self, nes: NesClient, config: SketchUiConfig = SketchUiConfig()) -> None:
        self.nes = nes
        self.config = config
        self._episodes: OrderedDict[str, EpisodeData] = OrderedDict()  # LRU of fetched episodes
        self._lock = threading.Lock()

    def _query(self, sql: str, params: list, what: str, *, max_rows: int = 10_000):
        try:
            return self.nes.query(sql, params, max_rows=max_rows)
        except NesError as e:
            raise _nes_failure(e, what) from None

    def settings(self) -> dict:
        return {"task": self.config.task, "annotator": self.config.annotator, "filter": self.config.filter,
                "default_where": DEFAULT_WHERE.replace("?", "'<task>'"), "cage_tasks": list(CAGE_TASKS),
                "success_threshold": SUCCESS_THRESHOLD}

    def tasks(self) -> dict:
        rows = self._query("SELECT DISTINCT task FROM episodes ORDER BY task", [], "tasks").rows
        found = [r[0] for r in rows if isinstance(r[0], str)]
        return {"tasks": sorted(set(found) | set(CAGE_TASKS))}

    def counts(self) -> dict:
        result = self._query("SELECT task, count(*) AS sketches, count(DISTINCT episode_id) AS episodes "
                             "FROM reward_sketches GROUP BY task ORDER BY task", [], "counts")
        return {"counts": [{"task": t, "sketches": int(s), "episodes": int(e)} for t, s, e in result.rows]}

    def queue(self, task: object, filter_sql: str | None = None, limit: int | None = None) -> dict:
        """Episodes to sketch for `task`, in the order to sketch them.

        `filter_sql` is a WHERE clause over `episodes` (default: complete and not yet sketched for the
        task), kept in the default order (demonstrations of the task, then agent/intervention, then the
        rest), or a whole read-only SELECT/WITH that returns an `episode_id` column, kept in its order.
        """
        task = _task(task)
        limit = self.config.queue_limit if limit is None else limit
        if not 1 <= limit <= self.config.queue_limit:
            raise ApiError(HTTPStatus.BAD_REQUEST, f"limit must be in [1, {self.config.queue_limit}]")
        filter_sql = filter_sql if filter_sql is not None else self.config.filter
        if filter_sql is not None and not filter_sql.strip():
            filter_sql = None
        if filter_sql is not None and len(filter_sql) > MAX_FILTER_CHARS:
            raise ApiError(HTTPStatus.BAD_REQUEST, f"filter: longer than {MAX_FILTER_CHARS} characters")
        if filter_sql is not None and FULL_QUERY_RE.match(filter_sql):
            return {"episodes": self._queue_of_query(task, filter_sql, limit), "filter": filter_sql}
        where, params = (DEFAULT_WHERE, [task]) if filter_sql is None else (filter_sql, [])
        # The clause goes in on its own lines so a trailing `-- comment` in it cannot eat the rest.
        sql = f"SELECT {QUEUE_COLUMNS} FROM episodes WHERE (\n{where}\n) ORDER BY {QUEUE_ORDER} LIMIT ?"
        result = self._query(sql, [task, *params, task, limit], "filter")
        return {"episodes": [self._queue_row(result.columns, r) for r in result.rows],
                "filter": filter_sql or DEFAULT_WHERE.replace("?", f"'{task}'")}

    def _queue_of_query(self, task: str, sql: str, limit: int) -> list[dict]:
        result = self._query(sql, [], "filter", max_rows=limit)
        if "episode_id" not in result.columns:
            raise ApiError(HTTPStatus.BAD_REQUEST,
                           f"filter: the query must return an episode_id column (it returned {result.columns})")
        column = result.columns.index("episode_id")
        ids = list(dict.fromkeys(r[column] for r in result.rows if isinstance(r[column], str)
                                 and EPISODE_ID_RE.match(r[column])))
        if not ids:
            return []
        marks = ", ".join("?" * len(ids))
        rows = self._query(f"SELECT {QUEUE_COLUMNS} FROM episodes WHERE episode_id IN ({marks})",
                           [task, *ids], "queue")
        by_id = {r[0]: self._queue_row(rows.columns, r) for r in rows.rows}
        return [by_id[i] for i in ids if i in by_id]

    @staticmethod
    def _queue_row(columns: list[str], row: tuple) -> dict:
        item = dict(zip(columns, row))
        item["env_success"] = None if item["env_success"] is None else bool(item["env_success"])
        return item

    def _episode_data(self, episode_id: str) -> EpisodeData:
        with self._lock:
            if episode_id in self._episodes:
                self._episodes.move_to_end(episode_id)
                return self._episodes[episode_id]
        try:
            data = self.nes.fetch_episode(episode_id)
        except NesError as e:
            if str(e).startswith("no storage answered"):
                raise _nes_failure(e, "episode") from None
            raise ApiError(HTTPStatus.NOT_FOUND, f"episode {episode_id}: {e}") from None
        if data.steps is None:
            raise ApiError(HTTPStatus.NOT_FOUND, f"episode {episode_id} has no steps stored")
        with self._lock:
            self._episodes[episode_id] = data
            while len(self._episodes) > self.config.cached_episodes:
                self._episodes.popitem(last=False)
        return data

    def episode(self, episode_id: object) -> dict:
        """One episode as the page needs it: what it is, its cameras, and the sketches it already has."""
        episode_id = _episode_id(episode_id)
        data = self._episode_data(episode_id)
        start, end = data.start, data.end
        sketches = self._query("SELECT annotator, task, created_time_ns, step_values FROM reward_sketches "
                               "WHERE episode_id = ? ORDER BY created_time_ns", [episode_id], "sketches").rows
        return {
            "episode_id": episode_id, "task": start.task, "episode_type": str(getattr(start.episode_type, "value",
                                                                                      start.episode_type)),
            "policy_name": start.policy_name, "policy_version": start.policy_version, "actor_id": start.actor_id,
            "num_steps": data.steps.num_steps, "control_period_s": start.control_period_s,
            "end_reason": None if end is None else str(getattr(end.end_reason, "value", end.end_reason)),
            "env_success": None if end is None else bool(end.env_success),
            "cameras": [{"name": c.name, "height": c.shape[0], "width": c.shape[1]} for c in start.cameras],
            # step_values arrive as hex of little-endian float32 (how NES's JSON replies carry blobs)
            "sketches": [{"annotator": a, "task": t, "created_time_ns": c,
                          "values": np.frombuffer(bytes.fromhex(v), "<f4").tolist() if isinstance(v, str) else None}
                         for a, t, c, v in sketches],
        }

    def frames(self, episode_id: object, camera: object) -> tuple[bytes, tuple[int, ...]]:
        """Every frame of one camera as raw RGB bytes, (T, H, W, 3) uint8 in C order, and that shape."""
        data = self._episode_data(_episode_id(episode_id))
        names = [c.name for c in data.start.cameras]
        if camera not in names:
            raise ApiError(HTTPStatus.NOT_FOUND, f"camera {camera!r} is not one of this episode's cameras {names}"[:300])
        frames = np.ascontiguousarray(data.steps.observations[camera], dtype=np.uint8)
        return frames.tobytes(), frames.shape

    def submit(self, body: object) -> dict:
        """Store one sketch through NES. A resubmission with the same sketch_id is stored once."""
        if not isinstance(body, dict):
            raise ApiError(HTTPStatus.BAD_REQUEST, "the body must be a JSON object")
        missing = [k for k in ("episode_id", "task", "annotator", "values") if k not in body]
        if missing:
            raise ApiError(HTTPStatus.BAD_REQUEST, f"missing {', '.join(missing)}")
        episode_id, task = _episode_id(body["episode_id"]), _task(body["task"])
        annotator = body["annotator"]
        if not isinstance(annotator, str) or not IDENTIFIER_RE.match(annotator):
            raise ApiError(HTTPStatus.BAD_REQUEST,
                           f"annotator must be 1-64 characters of [A-Za-z0-9_.-], got {annotator!r}"[:300])
        sketch_id = body.get("sketch_id") or uuid.uuid4().hex
        if not isinstance(sketch_id, str) or not EPISODE_ID_RE.match(sketch_id):
            raise ApiError(HTTPStatus.BAD_REQUEST, "sketch_id must be 32 lowercase hex digits")
        values = parse_values(body["values"])
        rows = self._query("SELECT num_steps, complete FROM episodes WHERE episode_id = ?", [episode_id],
                           "episode").rows
        if not rows:
            raise ApiError(HTTPStatus.NOT_FOUND, f"no episode {episode_id} in NES")
        num_steps = rows[0][0]
        if num_steps is not None and len(values) != num_steps:
            raise ApiError(HTTPStatus.BAD_REQUEST, f"values: {len(values)} values for an episode of {num_steps} steps")
        try:
            sketch = RewardSketch(sketch_id=sketch_id, episode_id=episode_id, annotator=annotator, task=task,
                                  values=values)
            status = self.nes.record(sketch)
        except WireError as e:
            raise ApiError(HTTPStatus.BAD_REQUEST, str(e)) from None
        except NesError as e:
            raise _nes_failure(e, "storage refused the sketch") from None
        log.info("sketch %s of episode %s by %s for %s: %s", sketch_id, episode_id, annotator, task, status)
        return {"status": status, "sketch_id": sketch_id, "episode_id": episode_id, "task": task,
                "annotator": annotator, "num_steps": len(values)}


class _Handler(BaseHTTPRequestHandler):
    server: _HttpServer
    protocol_version = "HTTP/1.1"
    server_version = "FlywheelSketch/1"

    def log_message(self, format: str, *args) -> None:  # noqa: A002 - the base class's signature
        log.debug("%s %s", self.address_string(), format % args)

    # -- time limits: a stalled or trickling client holds its thread for request_timeout_s at most

    def setup(self) -> None:
        self.timeout = self.server.api.config.request_timeout_s  # per recv: an idle client (StreamRequestHandler)
        super().setup()

    def handle_one_request(self) -> None:
        # Per request: however slowly the bytes come, the request must be in by the deadline. At it the
        # read side is shut, so the pending read ends and the reply (408) can still be written.
        self._deadline = threading.Timer(self.timeout, self._cut_off)
        self._deadline.daemon = True
        self._deadline.start()
        self._timed_out = False
        try:
            super().handle_one_request()
        except TimeoutError:  # idle past the timeout while waiting for a request line
            self.close_connection = True
        finally:
            self._deadline.cancel()

    def _cut_off(self) -> None:
        self._timed_out = True
        try:
            self.connection.shutdown(socket.SHUT_RD)
        except OSError:
            pass

    def _request_in(self) -> None:
        """The whole request has arrived: the handler's own work (a NES round trip) is not limited here."""
        self._deadline.cancel()
        if self._timed_out:
            raise ApiError(HTTPStatus.REQUEST_TIMEOUT, f"the request did not arrive within {self.timeout:g} s")

    # -- plumbing

    def _send(self, status: int, body: bytes, content_type: str, headers: dict | None = None) -> None:
        gzip_ok = "gzip" in self.headers.get("Accept-Encoding", "") and len(body) > 4096
        if gzip_ok:  # rendered frames shrink several-fold; level 1 keeps it cheap
            compressor = zlib.compressobj(1, zlib.DEFLATED, 31)
            body = compressor.compress(body) + compressor.flush()
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        if gzip_ok:
            self.send_header("Content-Encoding", "gzip")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, payload: dict) -> None:
        self._send(status, json.dumps(payload).encode(), "application/json")

    def _guarded(self, handle) -> None:
        try:
            self._check_host()
            handle()
        except ApiError as e:
            if self.command == "POST":  # its body may be unread: it must not be taken for the next request
                self.close_connection = True
            self._json(e.status, {"error": e.message})
        except (BrokenPipeError, ConnectionResetError):
            pass
        except Exception as e:  # noqa: BLE001 - one bad request must never take the server down
            log.exception("sketch ui: %s %s failed", self.command, self.path)
            self._json(HTTPStatus.INTERNAL_SERVER_ERROR, {"error": f"internal error: {type(e).__name__}: {e}"[:500]})

    def _check_host(self) -> None:
        # Only names of this machine: a page from elsewhere re-pointing its DNS at 127.0.0.1 gets nothing.
        host = self.headers.get("Host", "")
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        if host and name not in ("127.0.0.1", "localhost", "[::1]"):
            raise ApiError(HTTPStatus.FORBIDDEN, f"unexpected Host {host!r}: open the page at 127.0.0.1")

    # -- methods

    def do_GET(self) -> None:  # noqa: N802 - http.server's naming
        self._guarded(self._get_in_time)

    def do_HEAD(self) -> None:  # noqa: N802
        self._guarded(self._get_in_time)

    def _get_in_time(self) -> None:
        self._request_in()
        self._get()

    def do_POST(self) -> None:  # noqa: N802
        self._guarded(self._post)

    def _refuse(self) -> None:
        self._json(HTTPStatus.METHOD_NOT_ALLOWED, {"error": f"{self.command} is not supported here"})

    do_PUT = do_DELETE = do_PATCH = do_OPTIONS = _refuse  # noqa: N815

    def _get(self) -> None:
        url = urlsplit(self.path)
        query = {k: v[-1] for k, v in parse_qs(url.query, keep_blank_values=True).items()}
        path, api = url.path, self.server.api
        if path in ("/", "/index.html"):
            return self._static("index.html")
        if path.startswith("/static/"):
            return self._static(path[len("/static/"):])
        if path == "/api/config":
            return self._json(HTTPStatus.OK, api.settings())
        if path == "/api/tasks":
            return self._json(HTTPStatus.OK, api.tasks())
        if path == "/api/counts":
            return self._json(HTTPStatus.OK, api.counts())
        if path == "/api/queue":
            limit = query.get("limit")
            if limit is not None and not limit.isdigit():
                raise ApiError(HTTPStatus.BAD_REQUEST, "limit must be a positive integer")
            return self._json(HTTPStatus.OK, api.queue(query.get("task"), query.get("filter"),
                                                       None if limit is None else int(limit)))
        parts = path.split("/")  # ['', 'api', 'episodes', <id>, ('frames')]
        if len(parts) == 4 and parts[:3] == ["", "api", "episodes"]:
            return self._json(HTTPStatus.OK, api.episode(parts[3]))
        if len(parts) == 5 and parts[:3] == ["", "api", "episodes"] and parts[4] == "frames":
            body, shape = api.frames(parts[3], query.get("camera"))
            return self._send(HTTPStatus.OK, body, "application/octet-stream",
                              {"X-Frame-Shape": ",".join(map(str, shape)), "X-Frame-Dtype": "uint8"})
        raise ApiError(HTTPStatus.NOT_FOUND, f"no such page or endpoint: {path}"[:300])

    def _static(self, name: str) -> None:
        path = self.server.static_files.get(name)
        if path is None:
            raise ApiError(HTTPStatus.NOT_FOUND, f"no static file {name!r}"[:300])
        self._send(HTTPStatus.OK, path.read_bytes(), STATIC_TYPES[path.suffix])

    def _post(self) -> None:
        if urlsplit(self.path).path != "/api/sketches":
            raise ApiError(HTTPStatus.NOT_FOUND, "POST goes to /api/sketches")
        # JSON only: a cross-site form cannot send it without the browser asking first (CSRF).
        if self.headers.get("Content-Type", "").split(";")[0].strip().lower() != "application/json":
            raise ApiError(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "send the sketch as Content-Type: application/json")
        length = self.headers.get("Content-Length", "")
        if not length.isdigit():
            raise ApiError(HTTPStatus.LENGTH_REQUIRED, "Content-Length required")
        cap = self.server.api.config.max_body_bytes
        if int(length) > cap:
            raise ApiError(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, f"body over {cap} bytes")
        try:
            raw = self.rfile.read(int(length))
        except TimeoutError:  # idle past request_timeout_s mid-body
            raise ApiError(HTTPStatus.REQUEST_TIMEOUT, f"the body stalled for {self.timeout:g} s") from None
        if len(raw) != int(length):  # the deadline shut the read, or the client hung up
            raise ApiError(HTTPStatus.REQUEST_TIMEOUT, f"{len(raw)} of the promised {length} body bytes arrived "
                           f"within {self.timeout:g} s")
        self._request_in()
        try:
            body = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
            raise ApiError(HTTPStatus.BAD_REQUEST, f"the body is not valid JSON: {e}") from None
        self._json(HTTPStatus.OK, self.server.api.submit(body))


class _HttpServer(ThreadingHTTPServer):
    daemon_threads = True
    block_on_close = False

    def __init__(self, port: int, api: SketchApi) -> None:
        self.api = api
        self.static_files = {p.name: p for p in STATIC_DIR.iterdir() if p.suffix in STATIC_TYPES}
        super().__init__((HOST, port), _Handler)


class SketchServer:
    """The sketch UI served on 127.0.0.1 from a background thread; `close()` (or `with`) stops it."""

    def __init__(self, api: SketchApi) -> None:
        self.api = api
        self._http = _HttpServer(api.config.port, api)
        self._thread = threading.Thread(target=self._http.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="sketch-ui", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return self._http.server_address[1]

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self.port}/"

    def close(self) -> None:
        self._http.shutdown()
        self._http.server_close()
        self._thread.join(timeout=5)

    def __enter__(self) -> SketchServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
