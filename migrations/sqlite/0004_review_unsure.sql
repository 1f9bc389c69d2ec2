-- A box an annotator is unsure of, whatever its status: flagged for a second look.
ALTER TABLE review_boxes ADD COLUMN unsure INTEGER NOT NULL DEFAULT 0 CHECK (unsure IN (0, 1));
