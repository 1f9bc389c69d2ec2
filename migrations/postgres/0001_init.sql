-- la3d job store, PostgreSQL. Times are milliseconds since the Unix epoch (the coordinator's
-- clock); JSON is stored as TEXT.
CREATE TABLE datasets (
    id BIGSERIAL PRIMARY KEY,
    name TEXT NOT NULL UNIQUE,
    spec TEXT NOT NULL,
    cancelled BIGINT NOT NULL DEFAULT 0,
    images_total BIGINT NOT NULL,
    objects_total BIGINT NOT NULL,
    created_ms BIGINT NOT NULL
);

CREATE TABLE jobs (
    id BIGSERIAL PRIMARY KEY,
    dataset_id BIGINT NOT NULL REFERENCES datasets (id),
    kind TEXT NOT NULL,
    image_key BIGINT NOT NULL,
    image_id BIGINT NOT NULL,
    annotation_id BIGINT,
    payload TEXT NOT NULL,
    state TEXT NOT NULL,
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
CREATE INDEX jobs_claim ON jobs (state, kind, run_at_ms, id);
CREATE INDEX jobs_dataset ON jobs (dataset_id, state, kind);
CREATE INDEX jobs_image ON jobs (dataset_id, image_key, kind);
CREATE INDEX jobs_image_id ON jobs (dataset_id, image_id);

-- Object jobs become runnable in the same statement that marks their scene succeeded.
CREATE FUNCTION la3d_unblock_objects() RETURNS trigger AS $$
BEGIN
    UPDATE jobs SET state = 'available', run_at_ms = NEW.finished_ms
    WHERE dataset_id = NEW.dataset_id AND image_key = NEW.image_key
      AND kind = 'object' AND state = 'blocked';
    RETURN NULL;
END
$$ LANGUAGE plpgsql;
CREATE TRIGGER jobs_unblock AFTER UPDATE OF state ON jobs FOR EACH ROW
WHEN (NEW.kind = 'scene' AND NEW.state = 'succeeded' AND OLD.state <> 'succeeded')
EXECUTE FUNCTION la3d_unblock_objects();

CREATE TABLE attempts (
    job_id BIGINT NOT NULL REFERENCES jobs (id),
    attempt BIGINT NOT NULL,
    worker TEXT NOT NULL,
    started_ms BIGINT NOT NULL,
    finished_ms BIGINT,
    outcome TEXT,
    error_code TEXT,
    error_message TEXT,
    PRIMARY KEY (job_id, attempt)
);

CREATE TABLE skipped (
    dataset_id BIGINT NOT NULL REFERENCES datasets (id),
    image_id BIGINT NOT NULL,
    annotation_id BIGINT NOT NULL,
    code TEXT NOT NULL,
    detail TEXT NOT NULL
);
CREATE INDEX skipped_dataset ON skipped (dataset_id, code);

CREATE TABLE stage_times (
    id BIGSERIAL PRIMARY KEY,
    dataset_id BIGINT NOT NULL,
    stage TEXT NOT NULL,
    ms DOUBLE PRECISION NOT NULL
);
CREATE INDEX stage_times_dataset ON stage_times (dataset_id, id);

CREATE TABLE workers (
    id TEXT PRIMARY KEY,
    started_ms BIGINT NOT NULL,
    last_seen_ms BIGINT NOT NULL
);

CREATE TABLE counters (
    name TEXT PRIMARY KEY,
    value BIGINT NOT NULL
);
INSERT INTO counters (name, value) VALUES ('stale_results', 0), ('lease_expiries', 0);
