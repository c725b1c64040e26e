-- The progress bar on every step page needs "steps in the store, steps done, steps partial".
-- Counting `steps` and `step_fill` for that is O(steps) per page view; this histogram (how many
-- steps have `done` = 0, 1, 2, ... finished annotators) is kept by triggers on `step_fill`, so
-- the counts read a handful of rows whatever the store's size. Every step has exactly one
-- `step_fill` row (migration 0003), so the histogram's total is the number of steps.
CREATE TABLE fill_histogram (
    done  INTEGER PRIMARY KEY,
    steps INTEGER NOT NULL
);

INSERT INTO fill_histogram (done, steps)
    SELECT done, count(*) FROM step_fill GROUP BY done;

CREATE TRIGGER fill_histogram_insert AFTER INSERT ON step_fill
BEGIN
    INSERT INTO fill_histogram (done, steps) VALUES (NEW.done, 1)
        ON CONFLICT (done) DO UPDATE SET steps = steps + 1;
END;

-- Also fires for the DO UPDATE of an upsert into step_fill.
CREATE TRIGGER fill_histogram_update AFTER UPDATE OF done ON step_fill
    WHEN OLD.done IS NOT NEW.done
BEGIN
    UPDATE fill_histogram SET steps = steps - 1 WHERE done = OLD.done;
    INSERT INTO fill_histogram (done, steps) VALUES (NEW.done, 1)
        ON CONFLICT (done) DO UPDATE SET steps = steps + 1;
END;

CREATE TRIGGER fill_histogram_delete AFTER DELETE ON step_fill
BEGIN
    UPDATE fill_histogram SET steps = steps - 1 WHERE done = OLD.done;
END;
