-- Job kinds and states are the contract's enums (la3d-api's JobKind and JobState): the
-- schema refuses any other spelling.
ALTER TABLE jobs
    ADD CONSTRAINT jobs_kind_check CHECK (kind IN ('scene', 'object', 'noop')),
    ADD CONSTRAINT jobs_state_check
        CHECK (state IN ('blocked', 'available', 'running', 'succeeded', 'failed', 'cancelled'));
