-- Web app support: the queue must answer "who has finished this step?" in O(1) per step, for
-- every writer (web, API, CSV import), so the counts are kept by triggers on `labels` instead of
-- being recomputed from the labels table on every request.

-- Per (step, annotator): how many of the step's frontiers this annotator has a label for (n) and
-- how many the step has (needed). n >= needed means "this annotator has labelled the step"
-- (docs: labels CSV).
CREATE TABLE step_label_counts (
    step_id      INTEGER NOT NULL REFERENCES steps(id),
    annotator_id INTEGER NOT NULL REFERENCES annotators(id),
    n            INTEGER NOT NULL,
    needed       INTEGER NOT NULL,
    PRIMARY KEY (step_id, annotator_id)
);
-- "Steps this annotator has finished", for the progress bar and the progress page.
CREATE INDEX step_label_counts_done ON step_label_counts(annotator_id, step_id) WHERE n >= needed;

-- Per step: how many annotators have finished it; one row per step (made by a trigger when the
-- step is inserted), so "the first untouched step" is an index range scan (done = 0), not a scan
-- of every step.
CREATE TABLE step_fill (
    step_id INTEGER PRIMARY KEY REFERENCES steps(id),
    done    INTEGER NOT NULL
);
CREATE INDEX step_fill_by_done ON step_fill(done, step_id);

CREATE TRIGGER steps_fill_insert AFTER INSERT ON steps
BEGIN
    INSERT INTO step_fill (step_id, done) VALUES (NEW.id, 0);
END;
-- Whoever deletes a step (after its labels and frontiers) takes its counters with it.
CREATE TRIGGER steps_fill_delete BEFORE DELETE ON steps
BEGIN
    DELETE FROM step_fill WHERE step_id = OLD.id;
    DELETE FROM step_label_counts WHERE step_id = OLD.id;
END;

-- Leases are looked up by step when counting a step's occupied slots.
CREATE INDEX step_leases_by_step ON step_leases(step_id, expires_at_ms);
-- "My recent steps" and "back to my previous step" order an annotator's saved steps.
CREATE INDEX step_work_by_saved ON step_work(annotator_id, last_saved_at_ms);
CREATE INDEX label_history_by_annotator ON label_history(annotator_id, frontier_id);

-- Labels are only ever inserted or have their `label` changed (an upsert's DO UPDATE fires the
-- UPDATE trigger, which does not touch the counts); a delete (a future restore or purge) undoes
-- the count.
CREATE TRIGGER labels_count_insert AFTER INSERT ON labels
BEGIN
    INSERT INTO step_label_counts (step_id, annotator_id, n, needed)
        SELECT f.step_id, NEW.annotator_id, 1,
               (SELECT count(*) FROM frontiers g WHERE g.step_id = f.step_id)
        FROM frontiers f WHERE f.id = NEW.frontier_id
        ON CONFLICT (step_id, annotator_id) DO UPDATE SET n = n + 1;
    INSERT INTO step_fill (step_id, done)
        SELECT c.step_id, 1 FROM step_label_counts c
        WHERE c.step_id = (SELECT step_id FROM frontiers WHERE id = NEW.frontier_id)
          AND c.annotator_id = NEW.annotator_id AND c.n = c.needed
        ON CONFLICT (step_id) DO UPDATE SET done = done + 1;
END;

CREATE TRIGGER labels_count_delete AFTER DELETE ON labels
BEGIN
    UPDATE step_fill SET done = done - 1
        WHERE step_id = (SELECT step_id FROM frontiers WHERE id = OLD.frontier_id)
          AND EXISTS (SELECT 1 FROM step_label_counts c
                      WHERE c.step_id = (SELECT step_id FROM frontiers WHERE id = OLD.frontier_id)
                        AND c.annotator_id = OLD.annotator_id AND c.n = c.needed);
    UPDATE step_label_counts SET n = n - 1
        WHERE step_id = (SELECT step_id FROM frontiers WHERE id = OLD.frontier_id)
          AND annotator_id = OLD.annotator_id;
END;

-- A frontier added to a step after some annotators labelled it (the synthetic store writes
-- frontier by frontier) raises what they need; removing one lowers it. Either way the step's
-- done count is recomputed from the per-annotator counts.
CREATE TRIGGER frontiers_count_insert AFTER INSERT ON frontiers
BEGIN
    UPDATE step_label_counts SET needed = needed + 1 WHERE step_id = NEW.step_id;
    UPDATE step_fill SET done = (SELECT count(*) FROM step_label_counts c
                                 WHERE c.step_id = NEW.step_id AND c.n >= c.needed)
        WHERE step_id = NEW.step_id;
END;

CREATE TRIGGER frontiers_count_delete AFTER DELETE ON frontiers
BEGIN
    UPDATE step_label_counts SET needed = needed - 1 WHERE step_id = OLD.step_id;
    UPDATE step_fill SET done = (SELECT count(*) FROM step_label_counts c
                                 WHERE c.step_id = OLD.step_id AND c.n >= c.needed AND c.n > 0)
        WHERE step_id = OLD.step_id;
END;

-- Labels already in the store (a database migrated from version 1).
INSERT INTO step_label_counts (step_id, annotator_id, n, needed)
    SELECT f.step_id, l.annotator_id, count(*),
           (SELECT count(*) FROM frontiers g WHERE g.step_id = f.step_id)
    FROM labels l JOIN frontiers f ON f.id = l.frontier_id
    GROUP BY f.step_id, l.annotator_id;
INSERT INTO step_fill (step_id, done)
    SELECT s.id, (SELECT count(*) FROM step_label_counts c WHERE c.step_id = s.id AND c.n >= c.needed)
    FROM steps s;
