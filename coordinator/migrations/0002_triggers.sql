-- Attempt bookkeeping moves into triggers, so that a lease and a completion are each one
-- statement (atomic on its own) instead of a multi-statement transaction.
ALTER TABLE jobs ADD COLUMN stage_ms TEXT;

CREATE TRIGGER jobs_leased AFTER UPDATE OF state ON jobs
WHEN NEW.state = 'leased' AND OLD.state != 'leased'
BEGIN
    INSERT INTO attempts (job_id, attempt, worker_id, host, device, scheduler_ids, queued_at, started_at)
    SELECT NEW.id, NEW.attempt, NEW.lease_owner, w.host, w.device, w.scheduler_ids,
           COALESCE((SELECT MAX(ended_at) FROM attempts WHERE job_id = NEW.id), NEW.created_at), NEW.updated_at
    FROM (SELECT 1) LEFT JOIN workers w ON w.id = NEW.lease_owner;
    UPDATE workers SET current_job = NEW.id, last_heartbeat = NEW.updated_at WHERE id = NEW.lease_owner;
END;

CREATE TRIGGER jobs_done AFTER UPDATE OF state ON jobs
WHEN NEW.state = 'done' AND OLD.state = 'leased'
BEGIN
    UPDATE attempts SET ended_at = NEW.done_at, outcome = 'done', stage_ms = NEW.stage_ms
    WHERE job_id = NEW.id AND attempt = NEW.attempt;
    UPDATE workers SET current_job = NULL, last_heartbeat = NEW.done_at WHERE id = OLD.lease_owner;
END;
