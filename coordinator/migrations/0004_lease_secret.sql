-- A secret per lease, returned by /lease only to the worker that took it: heartbeat, complete,
-- fail and release must show it, so a lease cannot be acted on from its job id, attempt
-- number and holder's id alone (all three appear in statuses and logs).
ALTER TABLE jobs ADD COLUMN lease_secret TEXT;
