-- `x0 retry --force`: a finished job (and what depends on it) put back to pending, recorded.
CREATE TABLE invalidations (
    id           INTEGER PRIMARY KEY,
    job_id       INTEGER NOT NULL REFERENCES jobs (id),
    prior_state  TEXT NOT NULL,
    -- The job the user named; a dependent re-queued with it names that job here.
    cause        TEXT NOT NULL,
    at           INTEGER NOT NULL
);
