//! Synthetic stores for benchmarks and tests: many steps, frontiers and labels written straight
//! into the database (one write of the engine), without image decoding, so a bench can measure
//! the path under test alone.

use crate::calib::policy::Label;
use crate::calib::score::{Signal, step_scores};
use crate::store::{DataDir, Store, StoreError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rusqlite::{Connection, params};
use sha2::{Digest, Sha256};

/// What to generate.
#[derive(Debug, Clone)]
pub struct SynthSpec {
    /// Number of steps (episodes of 8 steps each).
    pub steps: u32,
    /// Frontiers per step.
    pub frontiers_per_step: u32,
    /// Annotators who label every frontier (created as accounts with random tokens).
    pub annotators: Vec<String>,
    /// Chance that the second and later annotators disagree with the first on a frontier.
    pub disagreement: f64,
    /// Seed of the generator.
    pub seed: u64,
}

impl Default for SynthSpec {
    fn default() -> Self {
        SynthSpec {
            steps: 800,
            frontiers_per_step: 7,
            annotators: vec!["ana".into(), "ben".into()],
            disagreement: 0.08,
            seed: 1,
        }
    }
}

const CATEGORIES: [&str; 7] = [
    "object recognition",
    "object localization",
    "attribute recognition",
    "spatial understanding",
    "object state recognition",
    "functional reasoning",
    "world knowledge",
];

/// A 1 × 1 grey PNG, stored once and shared by every synthetic frontier.
fn tiny_png() -> Vec<u8> {
    let img = image::GrayImage::from_raw(1, 1, vec![200]).expect("1x1");
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png)
        .expect("encode png");
    out.into_inner()
}

/// Writes a synthetic run into an empty store (the data folder's database, created and
/// migrated by [`Store::open`]). Labels correlate with the VLM score (low scores are more
/// often bad), like real ones; the result is the same for the same spec. One transaction: one
/// write of the engine of a store opened on `data` for it.
///
/// Each episode also gets a trace (the run format's optional fields, for the offline evaluation's
/// stability figures): frontiers keep their `key` and cell from one step to the next with
/// probability 0.7 (otherwise a new key at a new cell near the agent), the logged agent goes to
/// the VLM's argmax (`chosen`; null one step in ten, a memory snapshot) and moves up to 8 cells
/// towards it. These come from their own random stream, so the scores and labels are the same
/// as without them.
pub async fn generate(data: &DataDir, spec: &SynthSpec) -> Result<(), StoreError> {
    let (files, spec) = (data.clone(), spec.clone());
    let image = tokio::task::spawn_blocking(move || write_image(&files))
        .await
        .map_err(|e| StoreError::failed("synthetic store generator", e))??;
    let store = Store::open(data).await?;
    store
        .engine()
        .write(move |c, now| generate_in(c, &spec, &image, now))
        .await?;
    store.close().await;
    Ok(())
}

/// The synthetic image and its thumbnail in the image store: its SHA-256, size and thumbnail
/// hash.
fn write_image(data: &DataDir) -> Result<(String, usize, String), StoreError> {
    let png = tiny_png();
    let sha = hex::encode(Sha256::digest(&png));
    for path in [data.image_path(&sha), data.thumb_path(&sha)] {
        let write = || {
            std::fs::create_dir_all(path.parent().expect("a file in a folder"))?;
            std::fs::write(&path, &png)
        };
        write().map_err(|e| StoreError::failed(format!("cannot write {}", path.display()), e))?;
    }
    let thumb_sha = hex::encode(Sha256::digest(&png));
    Ok((sha, png.len(), thumb_sha))
}

/// Writes the synthetic rows inside the engine's write transaction.
fn generate_in(
    tx: &Connection,
    spec: &SynthSpec,
    (sha, png_len, thumb_sha): &(String, usize, String),
    now: i64,
) -> Result<(), StoreError> {
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let mut trace_rng = ChaCha8Rng::seed_from_u64(spec.seed ^ 0x7472_6163_6573);
    tx.execute(
        "INSERT OR IGNORE INTO images (sha256, mime, width, height, size_bytes, thumb_sha256) \
         VALUES (?, 'image/png', 1, 1, ?, ?)",
        params![sha, *png_len as i64, thumb_sha],
    )?;
    let run_id: i64 = tx.query_row(
        "INSERT INTO runs (name, source, dataset, notes, run_json_sha256, imported_at_ms) \
         VALUES (?, 'synthetic', 'synthetic', NULL, '', ?) RETURNING id",
        params![format!("synthetic-{}", spec.seed), now],
        |r| r.get(0),
    )?;
    let mut annotator_ids = Vec::new();
    for name in &spec.annotators {
        let token: [u8; 16] = rng.random();
        let id: i64 = tx.query_row(
            "INSERT INTO annotators (name, role, token_sha256, created_at_ms) \
             VALUES (?, 'annotator', ?, ?) RETURNING id",
            params![name, hex::encode(Sha256::digest(token)), now],
            |r| r.get(0),
        )?;
        annotator_ids.push(id);
    }
    {
        let mut episode_insert = tx.prepare(
            "INSERT INTO episodes (run_id, episode_id, scene_id, question, answer, category, content_sha256) \
             VALUES (?, ?, 'synthetic', ?, NULL, ?, '') RETURNING id",
        )?;
        let mut step_insert = tx.prepare(
            "INSERT INTO steps (episode_id, step, agent_row, agent_col, chosen_logged, chosen) \
             VALUES (?, ?, ?, ?, 1, ?) RETURNING id",
        )?;
        let mut frontier_insert = tx.prepare(
            "INSERT INTO frontiers (step_id, position, letter, image_sha256, cell_row, cell_col, key_json, logit, score, distance_m, distance_source) \
             VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, 'logged') RETURNING id",
        )?;
        let mut label_insert = tx.prepare(
            "INSERT INTO labels (frontier_id, annotator_id, label, updated_at_ms) VALUES (?, ?, ?, ?)",
        )?;
        let mut history_insert = tx.prepare(
            "INSERT INTO label_history (frontier_id, annotator_id, old_label, new_label, source, changed_at_ms) \
             VALUES (?, ?, NULL, ?, 'import', ?)",
        )?;
        let episodes = spec.steps.div_ceil(8);
        let mut made = 0;
        for e in 0..episodes {
            let category = CATEGORIES[e as usize % CATEGORIES.len()];
            let episode_id: i64 = episode_insert.query_row(
                params![
                    run_id,
                    format!("synth-{e:05}"),
                    format!("Synthetic question {e}?"),
                    category
                ],
                |r| r.get(0),
            )?;
            let mut agent: [i64; 2] = [
                trace_rng.random_range(20..80),
                trace_rng.random_range(20..80),
            ];
            let mut slots: Vec<(u32, [i64; 2])> = Vec::new();
            let mut next_key = 0u32;
            for t in 0..8 {
                if made == spec.steps {
                    break;
                }
                made += 1;
                for k in 0..spec.frontiers_per_step as usize {
                    if k >= slots.len() || !trace_rng.random_bool(0.7) {
                        let cell = [
                            agent[0] + trace_rng.random_range(-20..=20),
                            agent[1] + trace_rng.random_range(-20..=20),
                        ];
                        let slot = (next_key, cell);
                        next_key += 1;
                        if k < slots.len() {
                            slots[k] = slot;
                        } else {
                            slots.push(slot);
                        }
                    }
                }
                let logits: Vec<f64> = (0..spec.frontiers_per_step)
                    .map(|_| rng.random_range(-4.0..4.0))
                    .collect();
                let best =
                    (0..logits.len()).fold(0, |b, i| if logits[i] > logits[b] { i } else { b });
                let chosen = (!trace_rng.random_bool(0.1)).then_some(best);
                let step_id: i64 = step_insert.query_row(
                    params![
                        episode_id,
                        t,
                        agent[0],
                        agent[1],
                        chosen.map(|c| ((b'A' + c as u8) as char).to_string())
                    ],
                    |r| r.get(0),
                )?;
                let scores = step_scores(Signal::Logits(&logits)).expect("finite logits");
                for (i, (z, s)) in logits.iter().zip(&scores).enumerate() {
                    let letter = ((b'A' + i as u8) as char).to_string();
                    let distance: f64 = rng.random_range(0.5..12.0);
                    let (key, cell) = slots[i];
                    let fid: i64 = frontier_insert.query_row(
                        params![
                            step_id,
                            i as i64,
                            &letter,
                            sha,
                            cell[0],
                            cell[1],
                            key.to_string(),
                            z,
                            s,
                            distance
                        ],
                        |r| r.get(0),
                    )?;
                    let first_bad = rng.random_bool((1.0 - s).clamp(0.05, 0.95));
                    for (k, aid) in annotator_ids.iter().enumerate() {
                        let bad = if k > 0 && rng.random_bool(spec.disagreement) {
                            !first_bad
                        } else {
                            first_bad
                        };
                        let label = if bad { Label::Bad } else { Label::NotBad };
                        label_insert.execute(params![fid, aid, label, now])?;
                        history_insert.execute(params![fid, aid, label, now])?;
                    }
                }
                if let Some(c) = chosen {
                    let goal = slots[c].1;
                    for d in 0..2 {
                        agent[d] += (goal[d] - agent[d]).clamp(-8, 8);
                    }
                }
            }
        }
    }
    Ok(())
}

/// Labels most of an imported store as two annotators would (`bench import` times `status` on
/// it): accounts `bench-ana` and `bench-ben`; every step but one in ten labelled by both, one in
/// ten more by `bench-ana` alone; a frontier is bad when its score is below 0.3.
pub async fn label_most(store: &Store) -> Result<(), StoreError> {
    store
        .write(|tx, now| {
            for (name, hash) in [("bench-ana", "a"), ("bench-ben", "b")] {
                tx.execute(
                    "INSERT INTO annotators (name, role, token_sha256, created_at_ms) \
                     VALUES (?, 'annotator', ?, ?)",
                    params![name, hash, now],
                )?;
            }
            tx.execute(
                "INSERT INTO labels (frontier_id, annotator_id, label, updated_at_ms)
                 SELECT f.id, a.id, CASE WHEN f.score < 0.3 THEN 'bad' ELSE 'not_bad' END, ?
                   FROM frontiers f JOIN steps s ON s.id = f.step_id CROSS JOIN annotators a
                  WHERE s.id % 10 <> 0 AND (a.name = 'bench-ana' OR s.id % 10 <> 1)",
                [now],
            )?;
            Ok(())
        })
        .await
}
