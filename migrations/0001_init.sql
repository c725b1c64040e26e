-- ptp-calib schema, version 1. Never edit a landed migration: add a new numbered file.
-- Times are integer Unix milliseconds (UTC): durations (seconds per step, labels per hour) are
-- plain subtraction, and ordering is exact.

-- One row per imported run folder (docs: run folder format). A run is named by its folder name; its
-- run.json is hashed so a re-import of the same folder can be recognised.
CREATE TABLE runs (
    id            INTEGER PRIMARY KEY,
    name          TEXT NOT NULL UNIQUE,
    source        TEXT,
    dataset       TEXT,
    notes         TEXT,
    run_json_sha256 TEXT NOT NULL,
    imported_at_ms INTEGER NOT NULL
);

-- Images are content-addressed: 3D-Mem reuses a frontier's snapshot across steps, so each
-- distinct image is stored (and thumbnailed) once under images/<sha[0..2]>/<sha>.
-- thumb_sha256 is the hash of the derived JPEG thumbnail, kept so `check` can verify it too.
CREATE TABLE images (
    sha256        TEXT PRIMARY KEY,
    mime          TEXT NOT NULL CHECK (mime IN ('image/png', 'image/jpeg')),
    width         INTEGER NOT NULL,
    height        INTEGER NOT NULL,
    size_bytes    INTEGER NOT NULL,
    thumb_sha256  TEXT
);

-- An episode is one question asked of one scene. episode_id is the logger's id (globally
-- unique, equal to its folder name). content_sha256 covers episode.json and the hashes of the
-- images it references, so a re-import can tell "same content" (no-op) from "changed" (refused).
-- answer is stored for provenance but never shown to annotators.
CREATE TABLE episodes (
    id            INTEGER PRIMARY KEY,
    run_id        INTEGER NOT NULL REFERENCES runs(id),
    episode_id    TEXT NOT NULL UNIQUE,
    scene_id      TEXT,
    question      TEXT NOT NULL,
    answer        TEXT,
    category      TEXT,
    content_sha256 TEXT NOT NULL
);

-- One exploration step: what the agent saw when the VLM scored the frontiers.
-- occupancy_sha256 is the occupancy grid as an 8-bit grey PNG (the `rows` form is converted at
-- import), map_sha256 the map rendered for annotators (palette, trajectory, lettered markers),
-- logged_map_sha256 the logger's own map_image when it had one.
CREATE TABLE steps (
    id                INTEGER PRIMARY KEY,
    episode_id        INTEGER NOT NULL REFERENCES episodes(id),
    step              INTEGER NOT NULL CHECK (step >= 0),
    agent_row         INTEGER,
    agent_col         INTEGER,
    trajectory_json   TEXT,
    resolution_m      REAL,
    occupancy_sha256  TEXT REFERENCES images(sha256),
    map_sha256        TEXT REFERENCES images(sha256),
    logged_map_sha256 TEXT REFERENCES images(sha256),
    UNIQUE (episode_id, step)
);

-- A candidate frontier of a step, in the logger's order (position). letter is the id shown to
-- the VLM. Exactly one of logit / confidence is kept as logged; score is the recomputed step
-- score s = c / max c (1 for every argmax). distance_source says whether distance_m was logged
-- or computed from the occupancy grid at import (NULL distance: unreachable or unknown).
CREATE TABLE frontiers (
    id              INTEGER PRIMARY KEY,
    step_id         INTEGER NOT NULL REFERENCES steps(id),
    position        INTEGER NOT NULL,
    letter          TEXT NOT NULL,
    image_sha256    TEXT NOT NULL REFERENCES images(sha256),
    cell_row        INTEGER,
    cell_col        INTEGER,
    logit           REAL,
    confidence      REAL,
    score           REAL NOT NULL CHECK (score > 0 AND score <= 1),
    distance_m      REAL,
    distance_source TEXT CHECK (distance_source IN ('logged', 'computed')),
    CHECK ((logit IS NULL) <> (confidence IS NULL)),
    UNIQUE (step_id, letter),
    UNIQUE (step_id, position)
);
CREATE INDEX frontiers_by_image ON frontiers(image_sha256);

-- People. The login token is shown once and stored only as its SHA-256; revoking sets
-- revoked_at and every request checks it, so a revoked token stops working at once.
CREATE TABLE annotators (
    id            INTEGER PRIMARY KEY,
    name          TEXT NOT NULL UNIQUE,
    role          TEXT NOT NULL CHECK (role IN ('annotator', 'adjudicator', 'admin')),
    token_sha256  TEXT NOT NULL UNIQUE,
    created_at_ms INTEGER NOT NULL,
    revoked_at_ms INTEGER
);

-- Browser sessions opened by a login link or a pasted token; the cookie carries a random id
-- stored here only as a hash. Deleted on logout; useless once the annotator is revoked.
CREATE TABLE sessions (
    id_sha256     TEXT PRIMARY KEY,
    annotator_id  INTEGER NOT NULL REFERENCES annotators(id),
    created_at_ms INTEGER NOT NULL,
    expires_at_ms INTEGER NOT NULL
);

-- The current label of each annotator for each frontier. One row per (frontier, annotator):
-- the UNIQUE constraint makes a duplicate label impossible, whatever the client does.
CREATE TABLE labels (
    id            INTEGER PRIMARY KEY,
    frontier_id   INTEGER NOT NULL REFERENCES frontiers(id),
    annotator_id  INTEGER NOT NULL REFERENCES annotators(id),
    label         TEXT NOT NULL CHECK (label IN ('bad', 'not_bad')),
    updated_at_ms INTEGER NOT NULL,
    UNIQUE (frontier_id, annotator_id)
);
CREATE INDEX labels_by_annotator ON labels(annotator_id);

-- Append-only history of every label change (who, when, old -> new, through what), so weeks
-- of work can be audited and nothing is ever silently overwritten. Never updated or deleted.
CREATE TABLE label_history (
    id            INTEGER PRIMARY KEY,
    frontier_id   INTEGER NOT NULL REFERENCES frontiers(id),
    annotator_id  INTEGER NOT NULL REFERENCES annotators(id),
    old_label     TEXT CHECK (old_label IN ('bad', 'not_bad')),
    new_label     TEXT NOT NULL CHECK (new_label IN ('bad', 'not_bad')),
    source        TEXT NOT NULL CHECK (source IN ('web', 'api', 'import')),
    changed_at_ms INTEGER NOT NULL
);
CREATE INDEX label_history_by_frontier ON label_history(frontier_id);
CREATE TRIGGER label_history_append_only_update BEFORE UPDATE ON label_history
BEGIN SELECT RAISE(ABORT, 'label_history is append-only'); END;
CREATE TRIGGER label_history_append_only_delete BEFORE DELETE ON label_history
BEGIN SELECT RAISE(ABORT, 'label_history is append-only'); END;

-- Per (step, annotator) work record: when the annotator first opened the step and when they
-- last saved it. Feeds "median seconds per step" and "labels per hour" on the progress page.
CREATE TABLE step_work (
    step_id        INTEGER NOT NULL REFERENCES steps(id),
    annotator_id   INTEGER NOT NULL REFERENCES annotators(id),
    opened_at_ms   INTEGER NOT NULL,
    first_saved_at_ms INTEGER,
    last_saved_at_ms  INTEGER,
    seconds_spent  REAL,
    PRIMARY KEY (step_id, annotator_id)
);

-- A lease reserves a step for an annotator for a while (10 minutes, renewed while the page is
-- open) so the queue never hands one step to more annotators than it needs at once.
CREATE TABLE step_leases (
    step_id       INTEGER NOT NULL REFERENCES steps(id),
    annotator_id  INTEGER NOT NULL REFERENCES annotators(id),
    expires_at_ms INTEGER NOT NULL,
    PRIMARY KEY (step_id, annotator_id)
);
CREATE INDEX step_leases_by_annotator ON step_leases(annotator_id);

-- An annotator's flag on a step (broken images, unclear question, ...). Flagged steps are left
-- out of agreement and export and counted in the export manifest.
CREATE TABLE flags (
    step_id       INTEGER NOT NULL REFERENCES steps(id),
    annotator_id  INTEGER NOT NULL REFERENCES annotators(id),
    reason        TEXT NOT NULL,
    created_at_ms INTEGER NOT NULL,
    resolved_at_ms INTEGER,
    PRIMARY KEY (step_id, annotator_id)
);

-- An adjudicator's final decision on a frontier the annotators disagreed on, with an optional
-- note. One decision per frontier; a later decision replaces it (the history keeps the trail).
CREATE TABLE adjudications (
    frontier_id    INTEGER PRIMARY KEY REFERENCES frontiers(id),
    adjudicator_id INTEGER NOT NULL REFERENCES annotators(id),
    label          TEXT NOT NULL CHECK (label IN ('bad', 'not_bad')),
    note           TEXT,
    decided_at_ms  INTEGER NOT NULL
);

-- Append-only trail of adjudication decisions.
CREATE TABLE adjudication_history (
    id             INTEGER PRIMARY KEY,
    frontier_id    INTEGER NOT NULL REFERENCES frontiers(id),
    adjudicator_id INTEGER NOT NULL REFERENCES annotators(id),
    old_label      TEXT,
    new_label      TEXT NOT NULL,
    note           TEXT,
    changed_at_ms  INTEGER NOT NULL
);
