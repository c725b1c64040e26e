-- Each annotator's finished steps (a `step_label_counts` row with n >= needed), kept by triggers
-- on that table so the step page's "N done · M left for you" costs the same whatever an
-- annotator's history (counting their finished steps on every page grew with their work).
CREATE TABLE annotator_done (
    annotator_id INTEGER PRIMARY KEY,
    steps        INTEGER NOT NULL CHECK (steps >= 0)
);

INSERT INTO annotator_done (annotator_id, steps)
    SELECT annotator_id, count(*) FROM step_label_counts WHERE n >= needed GROUP BY annotator_id;

CREATE TRIGGER annotator_done_insert AFTER INSERT ON step_label_counts
    WHEN NEW.n >= NEW.needed
BEGIN
    INSERT INTO annotator_done (annotator_id, steps) VALUES (NEW.annotator_id, 1)
        ON CONFLICT (annotator_id) DO UPDATE SET steps = steps + 1;
END;

CREATE TRIGGER annotator_done_update AFTER UPDATE OF n, needed ON step_label_counts
    WHEN (OLD.n >= OLD.needed) IS NOT (NEW.n >= NEW.needed)
BEGIN
    INSERT INTO annotator_done (annotator_id, steps)
        VALUES (NEW.annotator_id, CASE WHEN NEW.n >= NEW.needed THEN 1 ELSE 0 END)
        ON CONFLICT (annotator_id) DO UPDATE
        SET steps = steps + CASE WHEN NEW.n >= NEW.needed THEN 1 ELSE -1 END;
END;

CREATE TRIGGER annotator_done_delete AFTER DELETE ON step_label_counts
    WHEN OLD.n >= OLD.needed
BEGIN
    UPDATE annotator_done SET steps = steps - 1 WHERE annotator_id = OLD.annotator_id;
END;

-- "Back to my previous step" orders an annotator's saved steps by (last_saved_at_ms, step_id):
-- with step_id in the index no sort is needed.
DROP INDEX step_work_by_saved;
CREATE INDEX step_work_by_saved ON step_work(annotator_id, last_saved_at_ms, step_id);
