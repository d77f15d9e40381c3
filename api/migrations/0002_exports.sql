-- Exports: a selection of a store version written as a dataset (LeRobot, UMI) by a runner,
-- kept for download until `expires_ms`. `queued` -> `running` (held by `owner` until
-- `lease_until_ms`; a lapsed lease is claimed again and the export starts over) ->
-- `succeeded` (files at `path` on the host `host`, or the object `location` of a bucket)
-- or `failed` (with `error`); a succeeded export whose time is up is `expired`, its files gone.
CREATE TABLE exports (
    id TEXT PRIMARY KEY,
    request TEXT NOT NULL,
    format TEXT NOT NULL,
    version BIGINT NOT NULL,
    episodes BIGINT NOT NULL,
    state TEXT NOT NULL,
    stage TEXT NOT NULL,
    done BIGINT NOT NULL,
    total BIGINT NOT NULL,
    error TEXT,
    report TEXT,
    bytes BIGINT,
    path TEXT,
    location TEXT,
    owner TEXT,
    lease_until_ms BIGINT NOT NULL,
    attempts BIGINT NOT NULL,
    created_by TEXT NOT NULL,
    created_ms BIGINT NOT NULL,
    updated_ms BIGINT NOT NULL,
    expires_ms BIGINT
);
CREATE INDEX exports_by_state ON exports (state, created_ms);
