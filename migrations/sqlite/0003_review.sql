-- Review: people refining a dataset's boxes. Each image under review is leased to one
-- annotator at a time and carries a version that every change must name (optimistic
-- concurrency: a stale page's change is refused). Every change is an event.
CREATE TABLE review_images (
    dataset_id BIGINT NOT NULL REFERENCES datasets (id),
    image_id BIGINT NOT NULL,
    state TEXT NOT NULL CHECK (state IN ('open', 'held', 'done')),
    holder TEXT,
    lease_token TEXT,
    lease_expires_ms BIGINT,
    version BIGINT NOT NULL DEFAULT 0,
    -- The review orders: the image's lowest box score, its first box's category.
    min_score DOUBLE PRECISION,
    category TEXT,
    discarded TEXT,
    time_ms BIGINT NOT NULL DEFAULT 0,
    PRIMARY KEY (dataset_id, image_id)
);
CREATE INDEX review_images_next ON review_images (dataset_id, state, min_score);

-- Each box's reviewed state: the box as it now is, and how it got there.
CREATE TABLE review_boxes (
    dataset_id BIGINT NOT NULL REFERENCES datasets (id),
    annotation_id BIGINT NOT NULL,
    image_id BIGINT NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('pseudo', 'accepted', 'refined', 'rejected', 'added')),
    box TEXT,
    -- The pipeline's box, its score and category, as they entered the review.
    pseudo TEXT,
    score DOUBLE PRECISION,
    category_name TEXT NOT NULL,
    reason TEXT,
    annotator TEXT,
    edits BIGINT NOT NULL DEFAULT 0,
    PRIMARY KEY (dataset_id, annotation_id)
);
CREATE INDEX review_boxes_image ON review_boxes (dataset_id, image_id);

CREATE TABLE review_events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    dataset_id BIGINT NOT NULL REFERENCES datasets (id),
    image_id BIGINT NOT NULL,
    annotation_id BIGINT,
    annotator TEXT NOT NULL,
    at_ms BIGINT NOT NULL,
    action TEXT NOT NULL,
    before_json TEXT,
    after_json TEXT,
    version BIGINT NOT NULL,
    -- 0 live, 1 undone (redo can bring it back), 2 dropped (a later change cleared redo)
    undone BIGINT NOT NULL DEFAULT 0 CHECK (undone IN (0, 1, 2)),
    -- An undo or redo names the event it acted on.
    target BIGINT
);
CREATE INDEX review_events_image ON review_events (dataset_id, image_id, id);
