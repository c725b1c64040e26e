-- The counters of migration 0003 kept without a temporary table per label.
--
-- SQLite runs an `INSERT ... SELECT` into a table that has triggers of its own through a
-- temporary table. The label trigger made two such inserts (into `step_label_counts` and
-- `step_fill`, which both have triggers), so every label saved opened and closed two temporary
-- tables: the largest part of a save's time. The same counts are kept here with an
-- `INSERT ... VALUES` and an `UPDATE`. `step_fill` has exactly one row per step (migration
-- 0003, and a trigger on `steps`), so updating it is what the upsert's conflict branch did.
DROP TRIGGER labels_count_insert;
CREATE TRIGGER labels_count_insert AFTER INSERT ON labels
BEGIN
    INSERT INTO step_label_counts (step_id, annotator_id, n, needed)
        VALUES ((SELECT step_id FROM frontiers WHERE id = NEW.frontier_id), NEW.annotator_id, 1,
                (SELECT count(*) FROM frontiers g
                 WHERE g.step_id = (SELECT step_id FROM frontiers WHERE id = NEW.frontier_id)))
        ON CONFLICT (step_id, annotator_id) DO UPDATE SET n = n + 1;
    UPDATE step_fill SET done = done + 1
        WHERE step_id = (SELECT step_id FROM frontiers WHERE id = NEW.frontier_id)
          AND EXISTS (SELECT 1 FROM step_label_counts c
                      WHERE c.step_id = step_fill.step_id AND c.annotator_id = NEW.annotator_id
                        AND c.n = c.needed);
END;
