-- The service's state: portable SQL that SQLite and PostgreSQL both run unchanged (TEXT ids,
-- BIGINT milliseconds since the Unix epoch), so that one code path serves both.

-- Bearer tokens: only the sha256 of a token is kept; `revoked_ms` set means refused.
CREATE TABLE tokens (
    name TEXT PRIMARY KEY,
    role TEXT NOT NULL,
    hash TEXT NOT NULL UNIQUE,
    created_ms BIGINT NOT NULL,
    revoked_ms BIGINT
);

-- Uploads: bytes stream to `path` in the service's directory; `received` is what the server
-- has (an interrupted upload continues from there); `sha256` is set once all bytes are in
-- and is unique among uploads, so the same bytes twice find the first upload and its job.
CREATE TABLE uploads (
    id TEXT PRIMARY KEY,
    filename TEXT NOT NULL,
    system TEXT,
    declared_size BIGINT,
    received BIGINT NOT NULL,
    sha256 TEXT UNIQUE,
    kind TEXT,
    state TEXT NOT NULL,
    path TEXT NOT NULL,
    job_id TEXT,
    created_by TEXT NOT NULL,
    created_ms BIGINT NOT NULL,
    updated_ms BIGINT NOT NULL
);

-- Ingest jobs: `queued` -> `running` (held by `owner` until `lease_until_ms`) -> `succeeded`
-- or `failed` (with `error`, one sentence). A running job whose lease lapsed (its server
-- died) is claimed again.
CREATE TABLE jobs (
    id TEXT PRIMARY KEY,
    upload_id TEXT NOT NULL,
    state TEXT NOT NULL,
    stage TEXT NOT NULL,
    done BIGINT NOT NULL,
    total BIGINT NOT NULL,
    error TEXT,
    report TEXT,
    version BIGINT,
    owner TEXT,
    lease_until_ms BIGINT NOT NULL,
    attempts BIGINT NOT NULL,
    created_ms BIGINT NOT NULL,
    updated_ms BIGINT NOT NULL
);
CREATE INDEX jobs_by_state ON jobs (state, created_ms);

-- Every write: who (token name), what, on what, when, and how it ended.
CREATE TABLE audit (
    id TEXT PRIMARY KEY,
    at_ms BIGINT NOT NULL,
    actor TEXT NOT NULL,
    action TEXT NOT NULL,
    target TEXT NOT NULL,
    result TEXT NOT NULL
);
CREATE INDEX audit_by_time ON audit (at_ms);
