-- Identity and behaviour fields of the run format (docs: run folder format; both optional in a run).
-- A frontier's `key` names the same frontier across the steps of an episode; it is kept as its
-- canonical JSON text (`7` or `"f7"`), so the integer 7 and the string "7" stay different keys.
-- A step's `chosen` is the letter (`frontiers.letter`) of the frontier the logged agent went to;
-- `chosen_logged` tells a run that logged `"chosen": null` (the agent went to a memory snapshot
-- or stopped) from one that logged nothing. Neither is ever shown to annotators: `chosen`
-- reveals the VLM's pick.
ALTER TABLE frontiers ADD COLUMN key_json TEXT;
ALTER TABLE steps ADD COLUMN chosen_logged INTEGER NOT NULL DEFAULT 0 CHECK (chosen_logged IN (0, 1));
ALTER TABLE steps ADD COLUMN chosen TEXT CHECK (chosen IS NULL OR chosen_logged = 1);
