"""Read-only SQL for NES users: queries that cannot write, by construction, on either backend.

Layers, outermost first (each alone stops a write; the outer ones give the clearer message):

1. `check_query`: one statement only, starting SELECT / WITH / VALUES / TABLE / EXPLAIN, with no
   data-changing keyword or side-effecting function outside string literals and quoted names.
2. SQLite (`sqlite_reader`): its own connection opened `mode=ro`, `PRAGMA query_only=ON`, and an
   authorizer that denies every action except reading tables and calling plain functions, so no
   ATTACH, PRAGMA, temp table or write is even compiled. A watchdog thread interrupts it at the timeout.
3. PostgreSQL (`postgres_reader`): its own connection with `default_transaction_read_only=on` and a
   statement timeout; every query runs in an explicit READ ONLY transaction that is always rolled
   back (so even a `set_config` would be undone), as a server-side prepared statement, which the
   server refuses to hold more than one statement. For a hard guarantee against superuser-only
   functions, give the store a login role that holds only SELECT (`query_url`, see docs/NES.md).
"""

from __future__ import annotations

import collections
import heapq
import itertools
import queue
import re
import sqlite3
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from decimal import Decimal
from pathlib import Path
from typing import Any
from urllib.parse import quote

from storage_service.schema import MetadataError


class QueryError(MetadataError):
    """The query is not valid SQL, names something that does not exist, or failed while running."""


class ReadOnlyViolation(QueryError):
    """The query would have changed something; nothing was changed."""


class QueryTimeout(QueryError):
    """The query ran past its time limit and was cancelled."""


@dataclass(frozen=True)
class QueryResult:
    columns: list[str]
    rows: list[tuple]
    truncated: bool = False  # more rows existed than `max_rows`; only the first `max_rows` are here
    elapsed_ms: float = field(default=0.0, compare=False)


# ---------------------------------------------------------------------------------------------
# layer 1: lexical check, shared by both backends

ALLOWED_FIRST_WORDS = ("select", "with", "values", "table", "explain")
DENIED_KEYWORDS = frozenset(
    "insert update delete drop create alter truncate grant revoke copy attach detach pragma vacuum "
    "reindex merge call lock listen notify unlisten into refresh cluster comment security import".split()
)
# Functions with side effects (settings, server files, other sessions, sequences, extensions).
DENIED_FUNCTION_RE = re.compile(
    r"\b(set_config|load_extension|nextval|setval|pg_terminate_backend|pg_cancel_backend|pg_reload_conf|"
    r"pg_rotate_logfile|pg_read_file|pg_read_binary_file|pg_ls_\w+|pg_stat_file|pg_switch_wal|pg_promote|"
    r"pg_create_\w+|pg_drop_\w+|pg_logical_\w+|pg_replication_\w+|pg_advisory\w*|pg_notify|lo_\w+|dblink\w*)\s*\(",
    re.IGNORECASE,
)
_TOKEN_RE = re.compile(
    r"""(?P<comment>--[^\n]*|/\*.*?(?:\*/|\Z))"""
    r"""|(?P<estring>[eE]'(?:[^'\\]|\\.|'')*(?:'|\Z))"""
    r"""|(?P<string>'(?:[^']|'')*(?:'|\Z))"""
    r"""|(?P<ident>"(?:[^"]|"")*(?:"|\Z)|`[^`]*(?:`|\Z)|\[[^\]]*(?:\]|\Z))"""
    r"""|(?P<dollar>\$(?P<tag>[A-Za-z_]\w*)?\$.*?(?:\$(?P=tag)?\$|\Z))"""
    r"""|(?P<code>[^-/'"`\[$eE]+|[-/$eE\[])""",
    re.DOTALL,
)


def _tokens(sql: str) -> Iterator[tuple[str, str]]:
    """(kind, text) pieces of `sql`: comment, estring, string, ident, dollar (quoted), or code."""
    for m in _TOKEN_RE.finditer(sql):
        yield m.lastgroup if m.lastgroup != "tag" else "dollar", m.group(0)


def check_query(sql: str) -> str:
    """`sql` without its trailing semicolon if it is one read-only statement; else ReadOnlyViolation/QueryError.

    This is the first, friendliest layer; the connection-level layers below enforce the same
    independently, so a gap here cannot become a write.
    """
    if not isinstance(sql, str) or not sql.strip():
        raise QueryError("empty query")
    # A comment becomes a space (as the SQL parsers read it: `SELECT/**/1` is `SELECT 1`).
    pieces = [("code", " ") if kind == "comment" else (kind, text) for kind, text in _tokens(sql)]
    while pieces and pieces[-1][0] == "code":  # drop trailing whitespace and semicolons
        tail = pieces[-1][1].rstrip(" \t\r\n;")
        if tail:
            pieces[-1] = ("code", tail)
            break
        pieces.pop()
    code = "".join(text if kind == "code" else " " for kind, text in pieces)  # literals and names blanked
    if ";" in code:
        raise ReadOnlyViolation("read-only query: only one statement is allowed")
    words = re.findall(r"[A-Za-z_][A-Za-z0-9_]*", code)
    if not words or words[0].lower() not in ALLOWED_FIRST_WORDS:
        first = words[0].upper() if words else "?"
        raise ReadOnlyViolation(f"read-only query: {first} is not allowed; a query starts with SELECT, WITH, VALUES or EXPLAIN")
    for word in words:
        if word.lower() in DENIED_KEYWORDS:
            raise ReadOnlyViolation(f"read-only query: {word.upper()} is not allowed")
    m = DENIED_FUNCTION_RE.search(code)
    if m:
        raise ReadOnlyViolation(f"read-only query: function {m.group(1)}() is not allowed")
    return "".join(text for _, text in pieces)


def to_pyformat(sql: str) -> str:
    """`?` markers outside literals as `%s`, literal `%` doubled: psycopg's style when parameters are passed."""
    out = []
    for kind, text in _tokens(sql):
        text = text.replace("%", "%%")
        out.append(text.replace("?", "%s") if kind == "code" else text)
    return "".join(out)


def _plain(value: object) -> object:
    """Backend-neutral Python value: numeric as float, memoryview as bytes."""
    if isinstance(value, Decimal):
        return float(value)
    if isinstance(value, memoryview):
        return bytes(value)
    return value


FETCH_CHUNK_ROWS = 1024


def value_bytes(value: object) -> int:
    """About the bytes `value` takes in a JSON reply (bytes travel as hex); never much less."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        return 2 * len(value) + 3
    if isinstance(value, str):
        return (len(value) if value.isascii() else 6 * len(value)) + 3
    return 24


class FetchTurns:
    """Threads fetching rows take turns, in arrival order, of at least `quantum_s` each; none waits
    longer than `wait_s` for its turn.

    Python's sqlite3 gives up the GIL around every `sqlite3_step`, that is once per row, and takes it
    back to build the row. With several threads fetching at once, each of those releases wakes a
    waiting thread on the other core only for it to find the GIL taken again: thousands of futex
    wake-ups per query, and the readers end up slower together than one alone (measured at 1M
    episodes on 2 cores: 4 readers 76 queries/s against 1 reader's 204). In turns, one thread converts
    rows at a time, at one thread's speed, and hands over only between chunks (`FETCH_CHUNK_ROWS`) once
    it has had `quantum_s` and another is waiting; what runs without the GIL (the statement's first
    step: sorts, aggregates, scans before the first row) still runs in parallel, outside the turns.
    A turn that lasts longer than `wait_s` (a chunk of rows that SQLite finds slowly, far apart in a
    scan) does not hold the next thread up: it fetches anyway, and (`_result`) fetches the rest of its
    rows without waiting for turns again.
    """

    def __init__(self, wait_s: float, quantum_s: float = 0.0):
        self.wait_s = wait_s
        self.quantum_s = quantum_s
        self._lock = threading.Lock()
        self._busy = False
        self._waiting: collections.deque[threading.Event] = collections.deque()

    def acquire(self) -> bool:
        """True once it is this thread's turn; False if `wait_s` ran out first (then it is nobody's)."""
        with self._lock:
            if not self._busy:
                self._busy = True
                return True
            mine = threading.Event()
            self._waiting.append(mine)
        if mine.wait(self.wait_s):
            return True
        with self._lock:
            if mine.is_set():  # handed over just as the wait ran out
                return True
            self._waiting.remove(mine)
            return False

    def release(self) -> None:
        with self._lock:
            if self._waiting:
                self._waiting.popleft().set()  # stays busy: handed over
            else:
                self._busy = False

    def contended(self) -> bool:
        """Whether a thread waits for a turn (a hint: read without the lock)."""
        return bool(self._waiting)

    @contextmanager
    def turn(self) -> Iterator[bool]:
        """`acquire` ... `release` as a context; yields whether it was this thread's turn."""
        mine = self.acquire()
        try:
            yield mine
        finally:
            if mine:
                self.release()


# One for the process: the GIL they share is the process's.
SQLITE_FETCH_TURNS = FetchTurns(wait_s=0.02, quantum_s=0.005)


def _result(cursor, max_rows: int, began: float, max_bytes: int | None = None, plain: bool = False,
            turns: FetchTurns | None = None) -> QueryResult:
    """At most `max_rows` rows, and no more than about `max_bytes` of them: fetched a chunk at a
    time, so a query's result is never held whole before it is cut. `plain`: the driver's values are
    already backend-neutral (as `_plain` would make them), so rows are kept as fetched. `turns`: the
    chunks are fetched in turns of these."""
    columns = [d[0] for d in cursor.description] if cursor.description else []
    rows: list[tuple] = []
    truncated, size = False, 2
    holding, since = False, 0.0
    try:
        while cursor.description and not truncated:
            want = min(FETCH_CHUNK_ROWS, max_rows + 1 - len(rows))
            if turns is not None and not holding:
                holding, since = turns.acquire(), time.perf_counter()
                if not holding:  # another's turn held past wait_s: the rest without turns, not wait_s each time
                    turns = None
            chunk = cursor.fetchmany(want)
            if holding and turns.contended() and time.perf_counter() - since >= turns.quantum_s:
                turns.release()
                holding = False
            if not chunk:
                break
            if plain and max_bytes is None:  # the common case, without a Python step per value
                truncated = len(rows) + len(chunk) > max_rows
                rows.extend(chunk[:max_rows - len(rows)])
                continue
            for r in chunk:
                row = tuple(_plain(v) for v in r)
                if max_bytes is not None:
                    size += sum(value_bytes(v) for v in row) + 3
                if len(rows) == max_rows or (max_bytes is not None and size > max_bytes):
                    truncated = True
                    break
                rows.append(row)
    finally:
        if holding:
            turns.release()
    return QueryResult(columns, rows, truncated, (time.perf_counter() - began) * 1e3)


def pages(query: Callable[..., Any], sql: str, params: Sequence = (), *, after: object, key_column: int = 0,
          **options) -> Iterator[Any]:
    """Keyset paging: the results of `query(sql, [*params, key], **options)`, page after page.

    For a slice too large for one result (a query's `max_rows`, a reply's bytes). `sql` takes the last
    key seen as its final `?` and pages on a column that orders the rows uniquely, through an index:

        SELECT episode_id, task FROM tags WHERE tag = ? AND episode_id > ? ORDER BY episode_id LIMIT 1000

    `after`: a key below every row's (`''` for text ids); `key_column`: where the key is in a row. The
    next page starts after the last row of this one, so a page cut short by `max_bytes` loses nothing,
    and each page costs what its own rows cost however deep into the slice it is. Stops at an empty
    page. `query` is any of MetadataStore.query, NesReader.query, wire.nes.NesClient.query.
    """
    while True:
        page = query(sql, [*params, after], **options)
        if not page.rows:
            return
        yield page
        after = page.rows[-1][key_column]


# ---------------------------------------------------------------------------------------------
# layer 2: SQLite

# Authorizer action codes that only read. Everything else (writes, DDL, PRAGMA, ATTACH, DETACH,
# transactions, savepoints, temp objects, ALTER, ANALYZE, virtual tables) is denied.
_SQLITE_READ_ACTIONS = frozenset({sqlite3.SQLITE_SELECT, sqlite3.SQLITE_READ, sqlite3.SQLITE_FUNCTION, sqlite3.SQLITE_RECURSIVE})
_SQLITE_ACTION_NAMES = {getattr(sqlite3, n): n.removeprefix("SQLITE_") for n in dir(sqlite3)
                        if n.startswith("SQLITE_") and isinstance(getattr(sqlite3, n), int) and n not in ("SQLITE_OK", "SQLITE_DENY", "SQLITE_IGNORE")}
_SQLITE_DENIED_FUNCTIONS = frozenset({"load_extension", "readfile", "writefile", "edit", "fts3_tokenizer"})


# Readers map the file (pages come from the OS page cache every connection shares, without a read() per
# page) and keep a larger private cache of decoded pages; sorts stay in memory.
SQLITE_MMAP_BYTES = 1 << 30
SQLITE_READER_PRAGMAS = (f"PRAGMA mmap_size = {SQLITE_MMAP_BYTES}", "PRAGMA cache_size = -32768",  # KiB: 32 MiB
                         "PRAGMA temp_store = MEMORY")


class _Watchdog:
    """One thread that interrupts SQLite statements running past their deadline (`Connection.interrupt`).

    It replaces a progress handler: that one calls into Python every few thousand VM instructions from
    inside `sqlite3_step`, which runs without the GIL, so each call has to take the GIL back. With
    several readers at once those calls queue behind whichever thread holds the GIL (converting its
    rows), and the readers end up taking turns instead of stepping in parallel (measured at 1M
    episodes: 4 readers gave half the queries/s of 1). This thread sleeps until the earliest deadline
    and takes the GIL only then. Thread-safe.
    """

    def __init__(self):
        self._cond = threading.Condition()
        self._heap: list[tuple[float, int]] = []  # (deadline on time.monotonic, ticket)
        self._armed: dict[int, sqlite3.Connection] = {}
        self._fired: set[int] = set()
        self._tickets = itertools.count()
        self._thread: threading.Thread | None = None
        self._wake_at = float("inf")  # when the thread wakes next on its own

    def arm(self, conn: sqlite3.Connection, deadline: float) -> int:
        """Interrupt `conn` at `deadline` unless `disarm`ed first; returns the ticket for `disarm`."""
        with self._cond:
            ticket = next(self._tickets)
            self._armed[ticket] = conn
            heapq.heappush(self._heap, (deadline, ticket))
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="sqlite-query-watchdog", daemon=True)
                self._thread.start()
            elif deadline < self._wake_at:  # rare: the thread sleeps towards a later time (or none)
                self._cond.notify()
            return ticket

    def disarm(self, ticket: int) -> bool:
        """Stop watching; True if the deadline had passed and the statement was interrupted."""
        with self._cond:
            if self._armed.pop(ticket, None) is None:
                self._fired.discard(ticket)
                return True
            while self._heap and self._heap[0][1] not in self._armed:  # finished ones: keep the heap small
                heapq.heappop(self._heap)
            return False

    def _run(self) -> None:
        with self._cond:
            while True:
                now = time.monotonic()
                while self._heap and (self._heap[0][0] <= now or self._heap[0][1] not in self._armed):
                    _, ticket = heapq.heappop(self._heap)
                    conn = self._armed.pop(ticket, None)
                    if conn is not None:  # still running: under the lock, so not a later query's
                        self._fired.add(ticket)
                        try:
                            conn.interrupt()
                        except sqlite3.Error:  # closed meanwhile: nothing left to stop
                            pass
                # A query's deadline is its start + the time limit, so later ones come later: the thread
                # wakes about once per time limit, not once per query.
                self._wake_at = self._heap[0][0] if self._heap else float("inf")
                self._cond.wait(self._heap[0][0] - now if self._heap else None)


_WATCHDOG = _Watchdog()


class SqliteReader:
    """A read-only connection to the SQLite file at `path` (which must exist).

    Holds no Python lock and runs no Python callback while SQLite steps, so readers on other threads
    step at once; the time limit is enforced by `_WATCHDOG` interrupting the connection.
    """

    def __init__(self, path: Path, timeout_s: float, busy_timeout_ms: int = 5000):
        uri = f"file:{quote(str(Path(path).resolve()))}?mode=ro"
        self.conn = sqlite3.connect(uri, uri=True, isolation_level=None, check_same_thread=False, timeout=busy_timeout_ms / 1e3)
        self.conn.execute("PRAGMA query_only = ON")
        self.conn.execute("PRAGMA trusted_schema = OFF")
        for pragma in SQLITE_READER_PRAGMAS:
            self.conn.execute(pragma)
        self.timeout_s = timeout_s
        self._denied: str | None = None
        self.conn.set_authorizer(self._authorize)  # called while a statement is prepared, not while it runs
        self._default_length_limit = self.conn.getlimit(sqlite3.SQLITE_LIMIT_LENGTH)

    def _authorize(self, action: int, arg1, arg2, db_name, trigger) -> int:
        if action in _SQLITE_READ_ACTIONS and not (action == sqlite3.SQLITE_FUNCTION and (arg2 or "").lower() in _SQLITE_DENIED_FUNCTIONS):
            return sqlite3.SQLITE_OK
        self._denied = " ".join(str(a) for a in (_SQLITE_ACTION_NAMES.get(action, action), arg1 or arg2) if a)
        return sqlite3.SQLITE_DENY

    def execute(self, sql: str, params: tuple, max_rows: int, max_bytes: int | None = None) -> QueryResult:
        """Run one statement (already `check_query`-ed or not: this connection cannot write either way).

        With `max_bytes`, no string or blob the query makes or reads may be longer (SQLite's length
        limit), so a query such as `SELECT zeroblob(1e9)` fails before it allocates.
        """
        self._denied = None
        began = time.perf_counter()
        self.conn.setlimit(sqlite3.SQLITE_LIMIT_LENGTH, max(1024, max_bytes) if max_bytes else self._default_length_limit)
        cursor = self.conn.cursor()
        ticket = _WATCHDOG.arm(self.conn, time.monotonic() + self.timeout_s)
        timed_out = False
        try:
            try:
                cursor.execute(sql, tuple(params))
                return _result(cursor, max_rows, began, max_bytes, plain=True, turns=SQLITE_FETCH_TURNS)
            finally:
                timed_out = _WATCHDOG.disarm(ticket)
        except (sqlite3.Warning, sqlite3.DatabaseError) as e:
            if "one statement" in str(e):
                raise ReadOnlyViolation("read-only query: only one statement is allowed") from None
            if self._denied is not None:
                raise ReadOnlyViolation(f"read-only query: {self._denied} is not allowed") from None
            msg = str(e)
            if "interrupted" in msg or timed_out:
                raise QueryTimeout(f"query ran past {self.timeout_s:g} s and was cancelled") from None
            if "readonly" in msg or "read-only" in msg or "query_only" in msg:
                raise ReadOnlyViolation(f"read-only query: {msg}") from None
            if "too big" in msg and max_bytes:
                raise QueryError(f"{msg}: a value would exceed the reply's {max_bytes} bytes") from None
            raise QueryError(msg) from None
        except (sqlite3.ProgrammingError, ValueError, OverflowError) as e:
            raise QueryError(str(e)) from None
        finally:
            cursor.close()  # ends the read transaction, so WAL checkpoints are not held back

    def close(self) -> None:
        self.conn.close()


# ---------------------------------------------------------------------------------------------
# layer 2: PostgreSQL


class PostgresReader:
    """A read-only session on the PostgreSQL database at `url` (opened on first use, reopened if lost)."""

    def __init__(self, url: str, timeout_s: float, connect_timeout_s: float = 5.0):
        self.url = url
        self.timeout_s = timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.conn = None

    def connect(self):
        import psycopg
        from psycopg.types.numeric import FloatLoader

        if self.conn is None or self.conn.closed or self.conn.broken:
            conn = psycopg.connect(self.url, autocommit=True, connect_timeout=max(1, round(self.connect_timeout_s)))
            conn.execute("SET default_transaction_read_only = on")
            conn.execute(f"SET statement_timeout = {max(1, int(self.timeout_s * 1000))}")
            # JIT-compiling a query the planner thinks costly (a million-row aggregate) takes tens of ms,
            # more than these queries run; numeric (sum, avg of integers) comes back as float, as from SQLite.
            conn.execute("SET jit = off")
            conn.adapters.register_loader("numeric", FloatLoader)
            conn.autocommit = False
            conn.read_only = True  # psycopg begins every transaction READ ONLY
            self.conn = conn
        return self.conn

    def execute(self, sql: str, params: tuple, max_rows: int, max_bytes: int | None = None) -> QueryResult:
        import psycopg

        try:
            conn = self.connect()
        except psycopg.Error as e:
            raise QueryError(f"cannot connect to PostgreSQL: {_first_line(e)}") from None
        began = time.perf_counter()
        try:
            limited = _limited(sql, max_rows)
            if limited is not None:
                try:
                    return self._run(conn, limited, params, max_rows, began, max_bytes)
                except psycopg.errors.QueryCanceled:
                    raise
                except psycopg.Error:  # not wrappable as written: its own error (or result) comes from itself
                    conn.rollback()
            return self._run(conn, sql, params, max_rows, began, max_bytes)
        except psycopg.errors.QueryCanceled:
            raise QueryTimeout(f"query ran past {self.timeout_s:g} s and was cancelled") from None
        except psycopg.Error as e:
            state = e.sqlstate or ""
            if "multiple commands" in str(e):
                raise ReadOnlyViolation("read-only query: only one statement is allowed") from None
            # 25xxx: refused by the READ ONLY transaction; 42501: insufficient privilege (a SELECT-only role)
            if state.startswith("25") or state == "42501":
                raise ReadOnlyViolation(f"read-only query: {_first_line(e)}") from None
            raise QueryError(_first_line(e)) from None
        except (TypeError, ValueError, IndexError) as e:  # wrong number or type of parameters
            raise QueryError(str(e)) from None
        finally:
            if not conn.closed:
                try:
                    conn.rollback()  # nothing a query did survives it, settings included
                except psycopg.Error:
                    conn.close()

    @staticmethod
    def _run(conn, sql: str, params: tuple, max_rows: int, began: float, max_bytes: int | None) -> QueryResult:
        with conn.cursor() as cursor:
            # prepare=True: the extended protocol, where the server refuses a second statement.
            cursor.execute(to_pyformat(sql) if params else sql, tuple(params) if params else None, prepare=True)
            return _result(cursor, max_rows, began, max_bytes, plain=True)

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()


_WRAPPABLE_RE = re.compile(r"\s*(select|with|values|table)\b", re.IGNORECASE)


def _limited(sql: str, max_rows: int) -> str | None:
    """`sql` asking the server for at most `max_rows` + 1 rows (one more tells that the rows were cut), or
    None where it is not a plain query (EXPLAIN, a leading comment).

    psycopg receives a result whole: without the limit the server would plan, produce and send every row
    (80 000 for a tag at 1M episodes) for `_result` to keep 10 000. With it, it plans for the first rows
    (a nested loop instead of a hash join) and stops there. A statement the wrapper breaks (a second
    statement, a data-modifying WITH) runs again as written, to fail as itself.
    """
    if not _WRAPPABLE_RE.match(sql):
        return None
    return f"SELECT * FROM ({sql}\n) AS nes_query LIMIT {int(max_rows) + 1}"


# ---------------------------------------------------------------------------------------------
# concurrency: a few readers, each running one query at a time


class ReaderPool:
    """Up to `size` read-only connections, opened on first need; concurrent queries each get their own.

    A query that finds all `size` busy waits at most `wait_s` for one, then fails with "busy" (the
    readers' own time limits bound how long that can last). Thread-safe.
    """

    def __init__(self, open_reader: Callable[[], SqliteReader | PostgresReader], size: int, wait_s: float):
        if size < 1:
            raise ValueError("query_readers must be >= 1")
        self._open = open_reader
        self.size = size
        self.wait_s = wait_s
        self._slots = threading.BoundedSemaphore(size)
        self._idle: queue.LifoQueue = queue.LifoQueue()  # the most recently used first: warm caches
        self._opened: list = []
        self._lock = threading.Lock()
        self._closed = False

    @contextmanager
    def reader(self) -> Iterator[SqliteReader | PostgresReader]:
        if not self._slots.acquire(timeout=self.wait_s):
            raise QueryError(f"busy: {self.size} queries are running; none finished within {self.wait_s:g} s, try again")
        try:
            try:
                reader = self._idle.get_nowait()
            except queue.Empty:
                with self._lock:
                    if self._closed:
                        raise QueryError("the store is closed") from None
                    reader = self._open()
                    self._opened.append(reader)
            try:
                yield reader
            finally:
                self._idle.put(reader)
        finally:
            self._slots.release()

    def execute(self, sql: str, params: tuple, max_rows: int, max_bytes: int | None = None) -> QueryResult:
        with self.reader() as reader:
            return reader.execute(sql, params, max_rows, max_bytes)

    def close(self) -> None:
        with self._lock:
            self._closed = True
            opened, self._opened = self._opened, []
        for reader in opened:
            reader.close()


def _first_line(e: Exception) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0]
