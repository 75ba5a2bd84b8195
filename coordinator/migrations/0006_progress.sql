-- The running attempt's progress as its last heartbeat reported it (JSON: stage, done, total,
-- elapsed_s), shown by `x0 status`; cleared when the job is leased again.
ALTER TABLE jobs ADD COLUMN progress TEXT;
