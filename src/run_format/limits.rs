//! What a run folder may hold at most (docs: run folder format). Every number a run
//! supplies is checked against these before anything is allocated for it, so no run, however
//! hostile, makes an import hold more than a bounded amount of memory.

/// Characters of a frontier `id` (letters as shown to the VLM; the map marker never grows with
/// it). An id also holds no whitespace, no control character and no `/` or `\\`.
pub const MAX_ID_CHARS: usize = 16;
/// Characters of an `episode_id`. It names the episode's folder, so it also holds no control
/// character and no `/` or `\\`, is not `.` or `..`, and neither starts nor ends with
/// whitespace.
pub const MAX_EPISODE_ID_CHARS: usize = 128;
/// Characters of an episode's `question` (at least one besides whitespace).
pub const MAX_QUESTION_CHARS: usize = 4096;
/// Characters of an episode's `answer`.
pub const MAX_ANSWER_CHARS: usize = 4096;
/// Characters of an episode's `category`.
pub const MAX_CATEGORY_CHARS: usize = 128;
/// Characters of an episode's `scene_id`.
pub const MAX_SCENE_ID_CHARS: usize = 256;
/// Characters of `run.json`'s `dataset`.
pub const MAX_DATASET_CHARS: usize = 256;
/// Characters of `run.json`'s `notes`.
pub const MAX_NOTES_CHARS: usize = 65_536;
/// Characters of a string frontier `key`.
pub const MAX_KEY_CHARS: usize = 64;
/// Bytes of one `episode.json` (64 MiB).
pub const MAX_EPISODE_JSON_BYTES: u64 = 64 << 20;
/// Bytes of `run.json` (1 MiB).
pub const MAX_RUN_JSON_BYTES: u64 = 1 << 20;
/// Points of one step's `trajectory`.
pub const MAX_TRAJECTORY_POINTS: usize = 100_000;
/// Frontiers of one step (the bound `prune` has too).
pub const MAX_FRONTIERS: usize = 256;
/// Rows and columns of an occupancy grid, each (at most 4,096² cells); also the bound of every
/// cell coordinate (`agent`, `trajectory`, `cell`).
pub const MAX_GRID_SIDE: usize = 4096;
/// Metres per occupancy cell.
pub const MAX_RESOLUTION_M: f64 = 100.0;
/// Width and height of a snapshot or logged map, each (at most 8,192² pixels).
pub const MAX_IMAGE_SIDE: u32 = 8192;
/// Bytes of one image file (128 MiB).
pub const MAX_IMAGE_BYTES: u64 = 128 << 20;

/// A character an id may not hold: a control character, or one that changes the direction of
/// the text around it (U+200E/F, U+202A–E, U+2066–9), which would let an id rewrite how a line
/// it appears in reads.
pub fn is_control(c: char) -> bool {
    c.is_control()
        || matches!(c, '\u{200E}' | '\u{200F}' | '\u{202A}'..='\u{202E}' | '\u{2066}'..='\u{2069}')
}

/// `bytes` for a message: `200.0 MiB`.
pub fn mib(bytes: u64) -> String {
    format!("{:.1} MiB", bytes as f64 / (1u64 << 20) as f64)
}
