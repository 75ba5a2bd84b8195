-- `error_class` holds an `ErrorClass` (protocol/src/job.rs, snake_case) or NULL, nothing else:
-- a write of any other text is refused, so readers may parse it as the enum.
CREATE TRIGGER jobs_error_class_insert BEFORE INSERT ON jobs
WHEN NEW.error_class IS NOT NULL AND NEW.error_class NOT IN
    ('bad_input', 'storage', 'oom', 'device_error', 'timeout', 'internal', 'interrupted', 'dependency_failed')
BEGIN
    SELECT RAISE(ABORT, 'jobs.error_class must be an ErrorClass');
END;

CREATE TRIGGER jobs_error_class_update BEFORE UPDATE OF error_class ON jobs
WHEN NEW.error_class IS NOT NULL AND NEW.error_class NOT IN
    ('bad_input', 'storage', 'oom', 'device_error', 'timeout', 'internal', 'interrupted', 'dependency_failed')
BEGIN
    SELECT RAISE(ABORT, 'jobs.error_class must be an ErrorClass');
END;

CREATE TRIGGER attempts_error_class_insert BEFORE INSERT ON attempts
WHEN NEW.error_class IS NOT NULL AND NEW.error_class NOT IN
    ('bad_input', 'storage', 'oom', 'device_error', 'timeout', 'internal', 'interrupted', 'dependency_failed')
BEGIN
    SELECT RAISE(ABORT, 'attempts.error_class must be an ErrorClass');
END;

CREATE TRIGGER attempts_error_class_update BEFORE UPDATE OF error_class ON attempts
WHEN NEW.error_class IS NOT NULL AND NEW.error_class NOT IN
    ('bad_input', 'storage', 'oom', 'device_error', 'timeout', 'internal', 'interrupted', 'dependency_failed')
BEGIN
    SELECT RAISE(ABORT, 'attempts.error_class must be an ErrorClass');
END;
