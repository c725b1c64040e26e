-- The annotator's page (issue 15) and the queue's blindness over time (issue 13).

-- "Unsure" per frontier is stored with the label it qualifies: it never changes the label, so
-- an unsure label counts in agreement and export like any other (only a flag leaves a step out).
ALTER TABLE labels ADD COLUMN unsure INTEGER NOT NULL DEFAULT 0 CHECK (unsure IN (0, 1));

-- The label history records unsure changes too, and whether the change was made after this
-- annotator had seen a later step of the same episode (the paper's annotators never saw future
-- frames: such an edit may use what the agent did next). Rows written before this migration
-- have old_unsure NULL and new_unsure 0.
ALTER TABLE label_history ADD COLUMN old_unsure INTEGER CHECK (old_unsure IN (0, 1));
ALTER TABLE label_history ADD COLUMN new_unsure INTEGER NOT NULL DEFAULT 0 CHECK (new_unsure IN (0, 1));
ALTER TABLE label_history ADD COLUMN after_later INTEGER NOT NULL DEFAULT 0 CHECK (after_later IN (0, 1));

-- Per (step, annotator): "unsure about this step" and a free-text note, saved with the labels.
-- A row exists only while one of them is set.
CREATE TABLE step_notes (
    step_id       INTEGER NOT NULL REFERENCES steps(id),
    annotator_id  INTEGER NOT NULL REFERENCES annotators(id),
    unsure        INTEGER NOT NULL CHECK (unsure IN (0, 1)),
    note          TEXT CHECK (note IS NULL OR length(note) BETWEEN 1 AND 2000),
    updated_at_ms INTEGER NOT NULL,
    PRIMARY KEY (step_id, annotator_id)
);

-- Append-only history of step_notes, like label_history.
CREATE TABLE step_note_history (
    id            INTEGER PRIMARY KEY,
    step_id       INTEGER NOT NULL REFERENCES steps(id),
    annotator_id  INTEGER NOT NULL REFERENCES annotators(id),
    old_unsure    INTEGER CHECK (old_unsure IN (0, 1)),
    new_unsure    INTEGER NOT NULL CHECK (new_unsure IN (0, 1)),
    old_note      TEXT,
    new_note      TEXT,
    source        TEXT NOT NULL CHECK (source IN ('web', 'api', 'import')),
    after_later   INTEGER NOT NULL DEFAULT 0 CHECK (after_later IN (0, 1)),
    changed_at_ms INTEGER NOT NULL
);
CREATE INDEX step_note_history_by_step ON step_note_history(step_id, annotator_id);
CREATE TRIGGER step_note_history_append_only_update BEFORE UPDATE ON step_note_history
BEGIN SELECT RAISE(ABORT, 'step_note_history is append-only'); END;
CREATE TRIGGER step_note_history_append_only_delete BEFORE DELETE ON step_note_history
BEGIN SELECT RAISE(ABORT, 'step_note_history is append-only'); END;

-- A skipped step stays unlabelled and goes to the end of this annotator's queue: it comes back
-- once nothing else is left for them. The row is removed when they save the step.
CREATE TABLE step_skips (
    step_id       INTEGER NOT NULL REFERENCES steps(id),
    annotator_id  INTEGER NOT NULL REFERENCES annotators(id),
    skipped_at_ms INTEGER NOT NULL,
    PRIMARY KEY (step_id, annotator_id)
);
CREATE INDEX step_skips_by_annotator ON step_skips(annotator_id, skipped_at_ms);

-- A revoked account's leases are dropped at once, whoever revokes it, so its reservations never
-- keep steps from the others (and those already in the store go now).
CREATE TRIGGER annotators_revoked_drop_leases AFTER UPDATE OF revoked_at_ms ON annotators
    WHEN NEW.revoked_at_ms IS NOT NULL
BEGIN
    DELETE FROM step_leases WHERE annotator_id = NEW.id;
END;
DELETE FROM step_leases
    WHERE annotator_id IN (SELECT id FROM annotators WHERE revoked_at_ms IS NOT NULL);

-- Continuity hints match a frontier across the steps of an episode by key.
CREATE INDEX frontiers_by_key ON frontiers(key_json) WHERE key_json IS NOT NULL;
-- "Seen a later step of this episode" and "my previous step of this episode" look up an
-- annotator's work rows by step.
CREATE INDEX step_work_by_annotator ON step_work(annotator_id, step_id);
