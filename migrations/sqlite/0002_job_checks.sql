-- Job kinds and states are the contract's enums (la3d-api's JobKind and JobState): the
-- schema refuses any other spelling. SQLite adds a CHECK only by rebuilding the table
-- (the store runs this with foreign keys off and checks them before it commits).
CREATE TABLE jobs_checked (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    dataset_id BIGINT NOT NULL REFERENCES datasets (id),
    kind TEXT NOT NULL CHECK (kind IN ('scene', 'object', 'noop')),
    image_key BIGINT NOT NULL,
    image_id BIGINT NOT NULL,
    annotation_id BIGINT,
    payload TEXT NOT NULL,
    state TEXT NOT NULL
        CHECK (state IN ('blocked', 'available', 'running', 'succeeded', 'failed', 'cancelled')),
    attempt BIGINT NOT NULL DEFAULT 0,
    max_attempts BIGINT NOT NULL,
    run_at_ms BIGINT NOT NULL,
    lease_token TEXT,
    lease_expires_ms BIGINT,
    worker TEXT,
    started_ms BIGINT,
    result TEXT,
    outcome TEXT,
    score DOUBLE PRECISION,
    error_code TEXT,
    error_message TEXT,
    finished_ms BIGINT
);
INSERT INTO jobs_checked SELECT * FROM jobs;
DROP TABLE jobs;
ALTER TABLE jobs_checked RENAME TO jobs;
CREATE INDEX jobs_claim ON jobs (state, kind, run_at_ms, id);
CREATE INDEX jobs_dataset ON jobs (dataset_id, state, kind);
CREATE INDEX jobs_image ON jobs (dataset_id, image_key, kind);
CREATE INDEX jobs_image_id ON jobs (dataset_id, image_id);

-- Object jobs become runnable in the same statement that marks their scene succeeded.
CREATE TRIGGER jobs_unblock AFTER UPDATE OF state ON jobs
WHEN NEW.kind = 'scene' AND NEW.state = 'succeeded' AND OLD.state <> 'succeeded'
BEGIN
    UPDATE jobs SET state = 'available', run_at_ms = NEW.finished_ms
    WHERE dataset_id = NEW.dataset_id AND image_key = NEW.image_key
      AND kind = 'object' AND state = 'blocked';
END;
