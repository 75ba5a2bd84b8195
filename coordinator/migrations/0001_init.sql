-- x0 job queue, version 1. Never edit a shipped migration: add a new file.
CREATE TABLE runs (
    id          INTEGER PRIMARY KEY CHECK (id = 1),
    run_dir     TEXT NOT NULL,
    dataset     TEXT,
    split       TEXT,
    task        TEXT,
    created_at  INTEGER NOT NULL
);

CREATE TABLE jobs (
    id             INTEGER PRIMARY KEY,
    kind           TEXT NOT NULL CHECK (kind IN ('onboard', 'eval', 'compute')),
    key            TEXT NOT NULL,
    params         TEXT NOT NULL,
    state          TEXT NOT NULL CHECK (state IN ('pending', 'leased', 'done', 'failed', 'cancelled')),
    -- Fencing token: increases with every lease, never decreases.
    attempt        INTEGER NOT NULL DEFAULT 0,
    -- Attempts that count against max_attempts (a drained/released lease does not).
    attempts_used  INTEGER NOT NULL DEFAULT 0,
    max_attempts   INTEGER NOT NULL DEFAULT 3,
    priority       INTEGER NOT NULL DEFAULT 0,
    lease_owner    TEXT,
    lease_expires  INTEGER,
    not_before     INTEGER NOT NULL DEFAULT 0,
    error_class    TEXT,
    error_message  TEXT,
    log_tail       TEXT,
    created_at     INTEGER NOT NULL,
    updated_at     INTEGER NOT NULL,
    done_at        INTEGER,
    UNIQUE (kind, key)
);
CREATE INDEX jobs_claim ON jobs (state, priority DESC, id);

CREATE TABLE job_deps (
    job_id  INTEGER NOT NULL REFERENCES jobs (id),
    dep_id  INTEGER NOT NULL REFERENCES jobs (id),
    PRIMARY KEY (job_id, dep_id)
);

CREATE TABLE attempts (
    id             INTEGER PRIMARY KEY,
    job_id         INTEGER NOT NULL REFERENCES jobs (id),
    attempt        INTEGER NOT NULL,
    worker_id      TEXT NOT NULL,
    host           TEXT,
    device         TEXT,
    scheduler_ids  TEXT,
    queued_at      INTEGER,
    started_at     INTEGER NOT NULL,
    ended_at       INTEGER,
    outcome        TEXT CHECK (outcome IN ('done', 'failed', 'expired', 'released')),
    error_class    TEXT,
    log_tail       TEXT,
    stage_ms       TEXT,
    UNIQUE (job_id, attempt)
);

CREATE TABLE workers (
    id              TEXT PRIMARY KEY,
    host            TEXT NOT NULL,
    pid             INTEGER,
    device          TEXT,
    scheduler_ids   TEXT,
    registered_at   INTEGER NOT NULL,
    last_heartbeat  INTEGER NOT NULL,
    current_job     INTEGER
);

CREATE TABLE artifacts (
    id       INTEGER PRIMARY KEY,
    job_id   INTEGER NOT NULL REFERENCES jobs (id),
    attempt  INTEGER NOT NULL,
    path     TEXT NOT NULL,
    size     INTEGER NOT NULL,
    sha256   TEXT NOT NULL,
    UNIQUE (job_id, path)
);
