//! `import` and `status`: a good run, the corpus of broken runs (each refused with its error
//! text, nothing written), re-import, changed content, and the CLI surface.

use crate::helpers::{TestData, bin, encoded, fresh_data};
use ptp_calib::images::render::{MARKER_RING, count_blobs};
use ptp_calib::ingest::{Options, import_run};
use ptp_calib::run_format::RunErrors;
use ptp_calib::store::status::Status;
use serde_json::{Value, json};
use std::path::{Path, PathBuf};

fn png_rgb(w: u32, h: u32, c: [u8; 3]) -> Vec<u8> {
    encoded(
        &image::RgbImage::from_pixel(w, h, image::Rgb(c)),
        image::ImageFormat::Png,
    )
}

fn jpeg_rgb(w: u32, h: u32, c: [u8; 3]) -> Vec<u8> {
    encoded(
        &image::RgbImage::from_pixel(w, h, image::Rgb(c)),
        image::ImageFormat::Jpeg,
    )
}

const ROWS: [&str; 5] = ["......", "......", ".####.", "......", "??????"];

fn grey_png(rows: &[&str]) -> Vec<u8> {
    let px: Vec<u8> = rows
        .iter()
        .flat_map(|r| {
            r.chars().map(|c| match c {
                '.' => 255,
                '#' => 0,
                '?' => 127,
                _ => 37,
            })
        })
        .collect();
    let img = image::GrayImage::from_raw(rows[0].len() as u32, rows.len() as u32, px).unwrap();
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

fn run_json() -> Value {
    json!({"format": "ptp-run", "version": 1, "source": "3d-mem", "dataset": "test"})
}

/// A valid two-step episode exercising both occupancy forms, logits and confidences, a logged
/// distance, an image reused across steps, PNG and JPEG snapshots.
fn episode(id: &str) -> Value {
    json!({
        "episode_id": id,
        "scene_id": "00826-BFRyYbPCCPE",
        "question": "Where can I wash my hands?",
        "answer": "In the bathroom sink",
        "category": "object localization",
        "steps": [
            {"step": 0, "agent": [1, 1], "trajectory": [[0, 0], [1, 0]],
             "occupancy": {"image": "maps/0.png", "resolution_m": 0.1},
             "map_image": "visualization/0_map.png",
             "frontiers": [
                {"id": "A", "image": "frontier/0_0.png", "cell": [3, 1], "logit": 11.2},
                {"id": "B", "image": "frontier/0_1.png", "cell": [1, 5], "logit": 9.7, "distance_m": 3.4}
             ]},
            {"step": 1, "agent": [1, 2],
             "occupancy": {"rows": ROWS, "resolution_m": 0.1},
             "frontiers": [
                {"id": "A", "image": "frontier/0_0.png", "cell": [3, 1], "confidence": 0.6},
                {"id": "B", "image": "frontier/1_1.jpg", "cell": [3, 5], "confidence": 0.3, "score": 0.5},
                {"id": "C", "image": "frontier/1_2.png", "confidence": 0.1}
             ]}
        ]
    })
}

/// Writes a run folder: run.json, and per episode its JSON plus the images `episode()` uses.
fn write_run(root: &Path, run: &Value, episodes: &[(&str, &Value)]) -> PathBuf {
    std::fs::create_dir_all(root.join("episodes")).unwrap();
    std::fs::write(root.join("run.json"), run.to_string()).unwrap();
    for (i, (folder, ep)) in episodes.iter().enumerate() {
        let d = root.join("episodes").join(folder);
        for sub in ["maps", "frontier", "visualization"] {
            std::fs::create_dir_all(d.join(sub)).unwrap();
        }
        std::fs::write(
            d.join("episode.json"),
            serde_json::to_string_pretty(ep).unwrap(),
        )
        .unwrap();
        let k = i as u8;
        std::fs::write(d.join("maps/0.png"), grey_png(&ROWS)).unwrap();
        std::fs::write(
            d.join("visualization/0_map.png"),
            png_rgb(60, 50, [k, 1, 2]),
        )
        .unwrap();
        std::fs::write(d.join("frontier/0_0.png"), png_rgb(640, 480, [k, 100, 200])).unwrap();
        std::fs::write(d.join("frontier/0_1.png"), png_rgb(320, 240, [k, 50, 50])).unwrap();
        std::fs::write(d.join("frontier/1_1.jpg"), jpeg_rgb(200, 100, [k, 200, 50])).unwrap();
        // Same content as 0_1.png: stored once.
        std::fs::write(d.join("frontier/1_2.png"), png_rgb(320, 240, [k, 50, 50])).unwrap();
    }
    root.to_path_buf()
}

fn ep_dir(run: &Path) -> PathBuf {
    run.join("episodes/ep1")
}

/// Sets (or adds) the value at a JSON pointer.
fn set(ep: &mut Value, pointer: &str, v: Value) {
    if let Some(slot) = ep.pointer_mut(pointer) {
        *slot = v;
        return;
    }
    let (parent, key) = pointer.rsplit_once('/').unwrap();
    ep.pointer_mut(parent)
        .and_then(Value::as_object_mut)
        .unwrap_or_else(|| panic!("no object at {parent}"))
        .insert(key.to_string(), v);
}

fn remove(ep: &mut Value, pointer: &str) {
    let (parent, key) = pointer.rsplit_once('/').unwrap();
    ep.pointer_mut(parent)
        .unwrap()
        .as_object_mut()
        .unwrap()
        .remove(key)
        .unwrap();
}

fn count_files(dir: &Path) -> usize {
    if !dir.exists() {
        return 0;
    }
    let mut n = 0;
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        n += if p.is_dir() { count_files(&p) } else { 1 };
    }
    n
}

async fn problems(t: &TestData, run: &Path) -> Vec<String> {
    let err = import_run(&t.store, run, &Options::default())
        .await
        .expect_err("the run must be refused");
    let errs = err
        .downcast_ref::<RunErrors>()
        .unwrap_or_else(|| panic!("not a RunErrors: {err:#}"));
    errs.problems.iter().map(|p| p.to_string()).collect()
}

#[tokio::test]
async fn good_run_is_imported_with_scores_distances_and_maps() {
    let t = fresh_data().await;
    let ep = episode("ep1");
    let run = write_run(&t.dir.path().join("run-a"), &run_json(), &[("ep1", &ep)]);
    let s = import_run(&t.store, &run, &Options::default())
        .await
        .unwrap();
    assert_eq!(
        (s.episodes_new, s.episodes_unchanged, s.steps, s.frontiers),
        (1, 0, 2, 5)
    );
    // 3 distinct snapshots (1_2.png has the bytes of 0_1.png), the occupancy PNG of step 0 and
    // the one converted from step 1's rows (one image if the bytes agree), 1 logged map, 2
    // rendered maps; 10 references in all.
    let rows_png = ptp_calib::images::grid_to_png(
        &ptp_calib::calib::grid::Grid::from_rows(&ROWS, 0.1).unwrap(),
    );
    let occupancy_images = if rows_png == grey_png(&ROWS) { 1 } else { 2 };
    assert_eq!(s.images_stored, 3 + occupancy_images + 1 + 2, "{s:?}");
    assert_eq!(s.images_deduplicated, 10 - s.images_stored);
    assert_eq!((s.distances_logged, s.distances_computed), (1, 3));

    let st = t.store.status(2).await.unwrap();
    assert_eq!(
        (st.runs, st.episodes, st.steps, st.frontiers, st.images),
        (1, 1, 2, 5, s.images_stored as i64)
    );
    assert_eq!(st.steps_untouched, 2);

    let rows: Vec<FrontierDb> = t.store.raw_rows("SELECT s.step, f.letter, f.logit, f.confidence, f.score, f.distance_m, f.distance_source
               FROM frontiers f JOIN steps s ON s.id = f.step_id ORDER BY s.step, f.position", ())
    .await
    .unwrap();
    assert_eq!(rows.len(), 5);
    // Step 0 from logits: s = exp(z - max z).
    assert_eq!(rows[0].4, 1.0);
    assert!((rows[1].4 - (9.7f64 - 11.2).exp()).abs() < 1e-12);
    // Agent (1,1) to (3,1): row 2 is a wall at cols 1..4 and no corner may be cut, so the path
    // is (1,0), (2,0), (3,0), (3,1): four orthogonal moves.
    let d = rows[0].5.unwrap();
    assert!((d - 0.4).abs() < 1e-9, "{d}");
    // Step 1, agent (1,2) to (3,5): (1,3), (1,4), (1,5), (2,5), (3,5).
    assert!((rows[3].5.unwrap() - 0.5).abs() < 1e-9, "{:?}", rows[3]);
    assert_eq!(rows[0].6.as_deref(), Some("computed"));
    assert_eq!(
        (rows[1].5, rows[1].6.as_deref()),
        (Some(3.4), Some("logged"))
    );
    // Step 1 from confidences: s = c / max c; C has no cell, so no distance.
    assert_eq!(rows[2].4, 1.0);
    assert!((rows[3].4 - 0.5).abs() < 1e-15);
    assert_eq!((rows[4].5, rows[4].6.as_deref()), (None, None));

    // Images are content-addressed files with thumbnails; each rendered map shows one marker
    // per frontier with a cell.
    let imgs: Vec<(String, Option<String>)> = t
        .store
        .raw_rows("SELECT sha256, thumb_sha256 FROM images", ())
        .await
        .unwrap();
    for (sha, thumb) in &imgs {
        let bytes = std::fs::read(t.data.image_path(sha)).unwrap();
        assert_eq!(&ptp_calib::ingest::sha256_hex(&bytes), sha);
        if let Some(th) = thumb {
            let tb = std::fs::read(t.data.thumb_path(sha)).unwrap();
            assert_eq!(&ptp_calib::ingest::sha256_hex(&tb), th);
            let ti = image::load_from_memory(&tb).unwrap();
            assert!(ti.width().max(ti.height()) <= 384);
        }
    }
    let thumbs = imgs.iter().filter(|i| i.1.is_some()).count();
    assert_eq!(thumbs, 3);
    let maps: Vec<(String, i64)> = t.store.raw_rows("SELECT s.map_sha256, COUNT(f.cell_row) FROM steps s JOIN frontiers f ON f.step_id = s.id
          GROUP BY s.id ORDER BY s.step", ())
    .await
    .unwrap();
    assert_eq!(maps.iter().map(|m| m.1).collect::<Vec<_>>(), [2, 2]);
    for (sha, n) in maps {
        let img = image::load_from_memory(&std::fs::read(t.data.image_path(&sha)).unwrap())
            .unwrap()
            .to_rgb8();
        assert_eq!(count_blobs(&img, MARKER_RING, 20) as i64, n);
    }
    let logged: Option<String> = t
        .store
        .raw_scalar("SELECT logged_map_sha256 FROM steps WHERE step = 0", ())
        .await
        .unwrap();
    assert!(logged.is_some());
    // No staging left behind.
    assert_eq!(count_files(&t.data.root().join("staging")), 0);
}

/// step, letter, logit, confidence, score, distance_m, distance_source
type FrontierDb = (
    i64,
    String,
    Option<f64>,
    Option<f64>,
    f64,
    Option<f64>,
    Option<String>,
);

type Mutation = Box<dyn Fn(&Path, &mut Value, &mut Value)>;

fn case(f: impl Fn(&Path, &mut Value, &mut Value) + 'static) -> Mutation {
    Box::new(f)
}

/// Writes `ep1` after `mutate` and replaces its JSON text by `raw(text)` when given.
fn broken_run(root: &Path, m: &Mutation) -> PathBuf {
    let mut run = run_json();
    let mut ep = episode("ep1");
    // Mutations that touch files need the folder first: write, mutate, write the JSON again.
    let dir = write_run(root, &run, &[("ep1", &ep)]);
    m(&dir, &mut run, &mut ep);
    if run != Value::Null {
        std::fs::write(dir.join("run.json"), run.to_string()).unwrap();
    }
    if ep != Value::Null {
        std::fs::write(ep_dir(&dir).join("episode.json"), ep.to_string()).unwrap();
    }
    dir
}

fn corpus() -> Vec<(&'static str, Mutation, &'static str)> {
    vec![
        (
            "missing run.json",
            case(|d, run, _| {
                *run = Value::Null;
                std::fs::remove_file(d.join("run.json")).unwrap();
            }),
            "run.json: is missing; a run folder holds run.json and episodes/<episode_id>/episode.json",
        ),
        (
            "run.json is a link leaving the run",
            case(|d, run, _| {
                let outside = d.parent().unwrap().join("outside-run.json");
                std::fs::write(&outside, run.to_string()).unwrap();
                std::fs::remove_file(d.join("run.json")).unwrap();
                std::os::unix::fs::symlink(&outside, d.join("run.json")).unwrap();
                *run = Value::Null;
            }),
            "run.json: leads outside the run folder through a link",
        ),
        (
            "episode.json is a link leaving the run",
            case(|d, _, ep| {
                let outside = d.parent().unwrap().join("outside-episode.json");
                std::fs::write(&outside, ep.to_string()).unwrap();
                let inside = ep_dir(d).join("episode.json");
                std::fs::remove_file(&inside).unwrap();
                std::os::unix::fs::symlink(&outside, &inside).unwrap();
                *ep = Value::Null;
            }),
            "episodes/ep1/episode.json: leads outside the run folder through a link",
        ),
        (
            "wrong format",
            case(|_, run, _| set(run, "/format", json!("ptp-ecdf"))),
            "run.json: format: must be \"ptp-run\", got \"ptp-ecdf\"",
        ),
        (
            "wrong version",
            case(|_, run, _| set(run, "/version", json!(2))),
            "run.json: version: unsupported version 2 (this build reads version 1)",
        ),
        (
            "invalid JSON",
            case(|d, _, ep| {
                *ep = Value::Null;
                std::fs::write(ep_dir(d).join("episode.json"), "{\"episode_id\": \"ep1\",")
                    .unwrap();
            }),
            "episodes/ep1/episode.json: invalid JSON: EOF while parsing a value at line 1 column 21",
        ),
        (
            "episode_id differs from folder",
            case(|_, _, ep| set(ep, "/episode_id", json!("ep2"))),
            "episodes/ep1/episode.json: episode_id: \"ep2\" differs from its folder name \"ep1\"",
        ),
        (
            "duplicate step",
            case(|_, _, ep| set(ep, "/steps/1/step", json!(0))),
            "episodes/ep1/episode.json: steps[1].step: step 0 appears twice (also at steps[0])",
        ),
        (
            "duplicate frontier id",
            case(|_, _, ep| set(ep, "/steps/0/frontiers/1/id", json!("A"))),
            "episodes/ep1/episode.json: steps[0].frontiers[1].id: \"A\" is used twice in this step",
        ),
        (
            "no logit or confidence",
            case(|_, _, ep| remove(ep, "/steps/0/frontiers/0/logit")),
            "episodes/ep1/episode.json: steps[0].frontiers[0]: needs exactly one of logit, confidence (has neither)",
        ),
        (
            "both logit and confidence",
            case(|_, _, ep| set(ep, "/steps/0/frontiers/0/confidence", json!(0.5))),
            "episodes/ep1/episode.json: steps[0].frontiers[0]: needs exactly one of logit, confidence (has both)",
        ),
        (
            "NaN logit",
            case(|d, _, ep| {
                let text = ep.to_string().replacen("11.2", "NaN", 1);
                *ep = Value::Null;
                std::fs::write(ep_dir(d).join("episode.json"), text).unwrap();
            }),
            "episodes/ep1/episode.json: steps[0].frontiers[0].logit: must be a finite number, got NaN",
        ),
        (
            "infinite logit",
            case(|d, _, ep| {
                let text = ep.to_string().replacen("9.7", "-Infinity", 1);
                *ep = Value::Null;
                std::fs::write(ep_dir(d).join("episode.json"), text).unwrap();
            }),
            "episodes/ep1/episode.json: steps[0].frontiers[1].logit: must be a finite number, got -Infinity",
        ),
        (
            "confidence 0",
            case(|_, _, ep| set(ep, "/steps/1/frontiers/0/confidence", json!(0))),
            "episodes/ep1/episode.json: steps[1].frontiers[0].confidence: must be in (0, 1], got 0",
        ),
        (
            "confidence above 1",
            case(|_, _, ep| set(ep, "/steps/1/frontiers/2/confidence", json!(1.5))),
            "episodes/ep1/episode.json: steps[1].frontiers[2].confidence: must be in (0, 1], got 1.5",
        ),
        (
            "score that disagrees",
            case(|_, _, ep| set(ep, "/steps/1/frontiers/1/score", json!(0.4))),
            "episodes/ep1/episode.json: steps[1].frontiers[1].score: 0.4 does not match the recomputed step score 0.500000000 (tolerance 1e-6)",
        ),
        (
            "missing image",
            case(|d, _, _| std::fs::remove_file(ep_dir(d).join("frontier/1_1.jpg")).unwrap()),
            "episodes/ep1/episode.json: steps[1].frontiers[1].image: \"frontier/1_1.jpg\" does not exist",
        ),
        (
            "truncated PNG",
            case(|d, _, _| {
                let p = ep_dir(d).join("frontier/0_0.png");
                let b = std::fs::read(&p).unwrap();
                std::fs::write(&p, &b[..b.len() / 2]).unwrap();
            }),
            "episodes/ep1/episode.json: steps[0].frontiers[0].image: \"frontier/0_0.png\": cannot be decoded as png:",
        ),
        (
            "text file named .png",
            case(|d, _, _| {
                std::fs::write(ep_dir(d).join("frontier/0_1.png"), "not an image\n").unwrap()
            }),
            "episodes/ep1/episode.json: steps[0].frontiers[1].image: \"frontier/0_1.png\": is not a PNG or JPEG image",
        ),
        (
            "../ path",
            case(|_, _, ep| {
                set(
                    ep,
                    "/steps/0/frontiers/1/image",
                    json!("../ep1/frontier/0_1.png"),
                )
            }),
            "episodes/ep1/episode.json: steps[0].frontiers[1].image: \"../ep1/frontier/0_1.png\" contains '..'; image paths must stay inside the episode folder",
        ),
        (
            "absolute path",
            case(|d, _, ep| {
                let abs = ep_dir(d).join("frontier/0_1.png");
                set(
                    ep,
                    "/steps/0/frontiers/1/image",
                    json!(abs.to_str().unwrap()),
                );
            }),
            "is an absolute path; image paths must be relative to the episode folder",
        ),
        (
            "symlink out of the run",
            case(|d, _, ep| {
                let outside = d.parent().unwrap().join("outside.png");
                std::fs::write(&outside, png_rgb(8, 8, [1, 2, 3])).unwrap();
                std::os::unix::fs::symlink(&outside, ep_dir(d).join("frontier/link.png")).unwrap();
                set(ep, "/steps/0/frontiers/1/image", json!("frontier/link.png"));
            }),
            "episodes/ep1/episode.json: steps[0].frontiers[1].image: \"frontier/link.png\" leads outside the run folder through a link",
        ),
        (
            "episode folder linked from outside the run",
            case(|d, _, _| {
                let elsewhere = d.parent().unwrap().join("elsewhere-ep9");
                std::fs::create_dir_all(&elsewhere).unwrap();
                std::fs::write(elsewhere.join("episode.json"), episode("ep9").to_string()).unwrap();
                std::os::unix::fs::symlink(&elsewhere, d.join("episodes/ep9")).unwrap();
            }),
            "episodes/ep9: leads outside the run folder through a link",
        ),
        (
            "occupancy pixel value 37",
            case(|d, _, _| {
                let mut rows = ROWS;
                rows[0] = "..x...";
                std::fs::write(ep_dir(d).join("maps/0.png"), grey_png(&rows)).unwrap();
            }),
            "episodes/ep1/episode.json: steps[0].occupancy.image: \"maps/0.png\": pixel (row 0, col 2) has grey value 37; use 255 free, 0 occupied, 127 unknown",
        ),
        (
            "rows of unequal length",
            case(|_, _, ep| set(ep, "/steps/1/occupancy/rows/2", json!(".##."))),
            "episodes/ep1/episode.json: steps[1].occupancy.rows[2]: has 4 cells but rows[0] has 6 (rows must be of equal length)",
        ),
        (
            "cell outside the grid",
            case(|_, _, ep| set(ep, "/steps/1/frontiers/1/cell", json!([5, 2]))),
            "episodes/ep1/episode.json: steps[1].frontiers[1].cell: [5, 2] is outside the occupancy grid (5 rows × 6 cols)",
        ),
        (
            "empty steps",
            case(|_, _, ep| set(ep, "/steps", json!([]))),
            "episodes/ep1/episode.json: steps: must hold at least one step",
        ),
        (
            "empty frontiers",
            case(|_, _, ep| set(ep, "/steps/0/frontiers", json!([]))),
            "episodes/ep1/episode.json: steps[0].frontiers: must hold at least one frontier",
        ),
        // The schema's constraints not covered above (migrations/: each CHECK, NOT NULL and
        // UNIQUE an import writes; duplicate steps and ids, logit/confidence above): refused by
        // the reader with the field named, never as a database error.
        (
            "frontiers.score CHECK (score > 0 AND score <= 1)",
            case(|_, _, ep| set(ep, "/steps/1/frontiers/1/confidence", json!(0))),
            "episodes/ep1/episode.json: steps[1].frontiers[1].confidence: must be in (0, 1], got 0",
        ),
        (
            "steps.step CHECK (step >= 0)",
            case(|_, _, ep| set(ep, "/steps/1/step", json!(-1))),
            "episodes/ep1/episode.json: steps[1].step: must be an integer >= 0, got -1",
        ),
        (
            "frontiers.letter NOT NULL",
            case(|_, _, ep| remove(ep, "/steps/1/frontiers/2/id")),
            "episodes/ep1/episode.json: steps[1].frontiers[2].id: is required",
        ),
        (
            "frontiers.image_sha256 NOT NULL",
            case(|_, _, ep| remove(ep, "/steps/1/frontiers/2/image")),
            "episodes/ep1/episode.json: steps[1].frontiers[2].image: is required",
        ),
        (
            "episodes.question NOT NULL",
            case(|_, _, ep| remove(ep, "/question")),
            "episodes/ep1/episode.json: question: is required",
        ),
        (
            "key of the wrong type",
            case(|_, _, ep| set(ep, "/steps/0/frontiers/1/key", json!([7]))),
            "episodes/ep1/episode.json: steps[0].frontiers[1].key: must be a string or an integer, got an array",
        ),
        (
            "fractional key",
            case(|_, _, ep| set(ep, "/steps/0/frontiers/1/key", json!(7.5))),
            "episodes/ep1/episode.json: steps[0].frontiers[1].key: must be a string or a 64-bit integer, got 7.5",
        ),
        (
            "key used twice in a step",
            case(|_, _, ep| {
                set(ep, "/steps/1/frontiers/0/key", json!("f7"));
                set(ep, "/steps/1/frontiers/2/key", json!("f7"));
            }),
            "episodes/ep1/episode.json: steps[1].frontiers[2].key: \"f7\" is used twice in this step (also at frontiers[0])",
        ),
        (
            "chosen names no frontier of the step",
            case(|_, _, ep| set(ep, "/steps/0/chosen", json!("C"))),
            "episodes/ep1/episode.json: steps[0].chosen: \"C\" is not the id of a frontier of this step",
        ),
        (
            "chosen of the wrong type",
            case(|_, _, ep| set(ep, "/steps/1/chosen", json!(1))),
            "episodes/ep1/episode.json: steps[1].chosen: must be the id of a frontier of this step or null, got a number",
        ),
        // The limits of docs: run folder format, each one past its edge (the edge itself is
        // imported by `the_largest_key_run_json_and_image_are_imported`).
        (
            "key of 65 characters",
            case(|_, _, ep| set(ep, "/steps/0/frontiers/1/key", json!("k".repeat(65)))),
            "episodes/ep1/episode.json: steps[0].frontiers[1].key: is 65 characters long; a key has at most 64",
        ),
        (
            "run.json of 1 MiB and a byte",
            case(|d, run, _| {
                std::fs::write(d.join("run.json"), padded(run, (1 << 20) + 1)).unwrap();
                *run = Value::Null;
            }),
            "run.json: is 1.0 MiB; a run.json has at most 1.0 MiB",
        ),
        (
            "image file of 128 MiB and a byte",
            case(|d, _, _| {
                // Sparse: refused from its length, never read.
                let f = std::fs::File::options()
                    .write(true)
                    .open(ep_dir(d).join("frontier/0_1.png"))
                    .unwrap();
                f.set_len((128 << 20) + 1).unwrap();
            }),
            "episodes/ep1/episode.json: steps[0].frontiers[1].image: \"frontier/0_1.png\": is 128.0 MiB; an image file has at most 128.0 MiB",
        ),
    ]
}

/// `v`'s JSON text padded with trailing spaces to exactly `len` bytes.
fn padded(v: &Value, len: usize) -> String {
    let mut text = v.to_string();
    assert!(text.len() <= len);
    text.push_str(&" ".repeat(len - text.len()));
    text
}

/// The edges of the limits are inside them: a 64-character key, a `run.json` of exactly 1 MiB,
/// and an image file of exactly 128 MiB (a valid PNG followed by padding) are imported.
/// Mutations checked: each limit made one smaller (or `>=` for `>`) fails this test, each made
/// larger fails the corpus above.
#[tokio::test]
async fn the_largest_key_run_json_and_image_are_imported() {
    let t = fresh_data().await;
    let mut ep = episode("ep1");
    let key = "k".repeat(64);
    set(&mut ep, "/steps/0/frontiers/1/key", json!(key));
    let run = write_run(&t.dir.path().join("edges"), &run_json(), &[("ep1", &ep)]);
    std::fs::write(run.join("run.json"), padded(&run_json(), 1 << 20)).unwrap();
    let img = ep_dir(&run).join("frontier/0_0.png");
    let f = std::fs::File::options().write(true).open(&img).unwrap();
    f.set_len(128 << 20).unwrap();
    drop(f);
    let summary = import_run(&t.store, &run, &Options::default())
        .await
        .unwrap_or_else(|e| panic!("the edges of the limits were refused: {e:#}"));
    assert_eq!(summary.episodes_new, 1);
    let stored: String = t
        .store
        .raw_scalar(
            "SELECT key_json FROM frontiers f JOIN steps s ON s.id = f.step_id \
             WHERE s.step = 0 AND f.letter = 'B'",
            (),
        )
        .await
        .unwrap();
    assert_eq!(stored, format!("\"{key}\""));
}

#[tokio::test]
async fn broken_runs_are_refused_with_their_error_and_nothing_written() {
    let t = fresh_data().await;
    // A store that already holds a run, so "unchanged" is not trivially zero.
    let other = episode("other-ep");
    let seed = write_run(
        &t.dir.path().join("seed-run"),
        &run_json(),
        &[("other-ep", &other)],
    );
    import_run(&t.store, &seed, &Options::default())
        .await
        .unwrap();
    let before: Status = t.store.status(2).await.unwrap();
    let images_before = count_files(&t.data.root().join("images"));
    let thumbs_before = count_files(&t.data.root().join("thumbs"));
    assert!(before.frontiers > 0);

    for (i, (name, mutation, expected)) in corpus().into_iter().enumerate() {
        let run = broken_run(&t.dir.path().join(format!("broken-{i}")), &mutation);
        let found = problems(&t, &run).await;
        assert!(
            found.iter().any(|p| p.contains(expected)),
            "{name}: expected {expected:?} among {found:#?}"
        );
        assert!(
            found.iter().all(|p| !p.contains("constraint")),
            "{name}: {found:#?}"
        );
        assert_eq!(
            t.store.status(2).await.unwrap(),
            before,
            "{name}: status changed"
        );
        assert_eq!(
            count_files(&t.data.root().join("images")),
            images_before,
            "{name}"
        );
        assert_eq!(
            count_files(&t.data.root().join("thumbs")),
            thumbs_before,
            "{name}"
        );
        assert_eq!(count_files(&t.data.root().join("staging")), 0, "{name}");
    }
}

#[tokio::test]
async fn every_problem_of_a_run_is_reported_not_just_the_first() {
    let t = fresh_data().await;
    let root = t.dir.path().join("many");
    let mut ep1 = episode("ep1");
    set(&mut ep1, "/steps/0/frontiers/0/confidence", json!(0.5));
    set(&mut ep1, "/steps/1/frontiers/2/confidence", json!(2));
    let mut ep2 = episode("ep2");
    set(&mut ep2, "/steps/0/agent", json!([1, 6]));
    let mut ep3 = episode("ep3");
    set(&mut ep3, "/question", json!(""));
    let mut run_meta = run_json();
    set(&mut run_meta, "/version", json!(3));
    let run = write_run(
        &root,
        &run_meta,
        &[("ep1", &ep1), ("ep2", &ep2), ("ep3", &ep3)],
    );
    std::fs::write(run.join("episodes/ep2/frontier/0_1.png"), b"garbage").unwrap();
    let found = problems(&t, &run).await;
    assert_eq!(
        found,
        [
            "run.json: version: unsupported version 3 (this build reads version 1)",
            "episodes/ep1/episode.json: steps[0].frontiers[0]: needs exactly one of logit, confidence (has both)",
            "episodes/ep1/episode.json: steps[1].frontiers[2].confidence: must be in (0, 1], got 2",
            "episodes/ep2/episode.json: steps[0].frontiers[1].image: \"frontier/0_1.png\": is not a PNG or JPEG image",
            "episodes/ep2/episode.json: steps[0].agent: [1, 6] is outside the occupancy grid (5 rows × 6 cols)",
            "episodes/ep3/episode.json: question: must not be empty",
        ]
    );
    assert_eq!(t.store.status(2).await.unwrap(), Status::default());
}

#[tokio::test]
async fn importing_twice_changes_nothing() {
    let t = fresh_data().await;
    let (a, b) = (episode("ep1"), episode("ep2"));
    let run = write_run(
        &t.dir.path().join("twice"),
        &run_json(),
        &[("ep1", &a), ("ep2", &b)],
    );
    let first = import_run(&t.store, &run, &Options::default())
        .await
        .unwrap();
    assert_eq!(first.episodes_new, 2);
    let st1 = t.store.status(2).await.unwrap();
    let files1 = count_files(&t.data.root().join("images"));
    // Reformatting the JSON is not a change of content.
    let pretty = std::fs::read_to_string(run.join("episodes/ep1/episode.json")).unwrap();
    let v: Value = serde_json::from_str(&pretty).unwrap();
    std::fs::write(run.join("episodes/ep1/episode.json"), v.to_string()).unwrap();
    let second = import_run(&t.store, &run, &Options::default())
        .await
        .unwrap();
    assert_eq!(
        (
            second.episodes_new,
            second.episodes_unchanged,
            second.steps,
            second.images_stored
        ),
        (0, 2, 0, 0)
    );
    assert_eq!(t.store.status(2).await.unwrap(), st1);
    assert_eq!(count_files(&t.data.root().join("images")), files1);

    // A copy of the run under another name holds nothing new either.
    let copy = write_run(
        &t.dir.path().join("twice-copy"),
        &run_json(),
        &[("ep1", &a), ("ep2", &b)],
    );
    let again = import_run(&t.store, &copy, &Options::default())
        .await
        .unwrap();
    assert_eq!((again.episodes_new, again.episodes_unchanged), (0, 2));
    assert_eq!(t.store.status(2).await.unwrap(), st1);

    // Adding an episode to the run imports just that one.
    let c = episode("ep3");
    write_run(&run, &run_json(), &[("ep3", &c)]);
    let third = import_run(&t.store, &run, &Options::default())
        .await
        .unwrap();
    assert_eq!((third.episodes_new, third.episodes_unchanged), (1, 2));
    let st3 = t.store.status(2).await.unwrap();
    assert_eq!((st3.runs, st3.episodes, st3.steps), (1, 3, 6));
}

#[tokio::test]
async fn a_changed_episode_is_refused_with_what_differs() {
    let t = fresh_data().await;
    let a = episode("ep1");
    let run = write_run(&t.dir.path().join("changed"), &run_json(), &[("ep1", &a)]);
    import_run(&t.store, &run, &Options::default())
        .await
        .unwrap();
    let before = t.store.status(2).await.unwrap();
    let images_before = count_files(&t.data.root().join("images"));

    let mut changed = episode("ep1");
    set(&mut changed, "/steps/0/frontiers/0/logit", json!(12.5));
    set(&mut changed, "/question", json!("Where is the towel?"));
    std::fs::write(run.join("episodes/ep1/episode.json"), changed.to_string()).unwrap();
    // A new episode in the same run must not slip in either: all or nothing.
    let d = episode("ep4");
    write_run(&run, &run_json(), &[("ep4", &d)]);
    // A changed image is a changed episode too.
    std::fs::write(
        run.join("episodes/ep1/frontier/1_1.jpg"),
        jpeg_rgb(200, 100, [9, 9, 9]),
    )
    .unwrap();
    let found = problems(&t, &run).await;
    assert_eq!(found.len(), 1, "{found:#?}");
    let p = &found[0];
    assert!(p.starts_with("episodes/ep1/episode.json: episode \"ep1\" was imported before with different content, refusing to change it: "), "{p}");
    assert!(
        p.contains("question: was \"Where can I wash my hands?\", now \"Where is the towel?\""),
        "{p}"
    );
    assert!(
        p.contains("step 0 frontier A logit: was 11.2, now 12.5"),
        "{p}"
    );
    assert!(p.contains("step 1 frontier B image: was "), "{p}");
    assert_eq!(t.store.status(2).await.unwrap(), before);
    assert_eq!(count_files(&t.data.root().join("images")), images_before);
    let ep4: Vec<i64> = t
        .store
        .raw_column("SELECT id FROM episodes WHERE episode_id = 'ep4'", ())
        .await
        .unwrap();
    assert_eq!(ep4.first(), None);
}

fn cli(data: &Path, args: &[&str]) -> (i32, String, String) {
    let out = std::process::Command::new(bin())
        .arg("--data")
        .arg(data)
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

#[test]
fn cli_import_prints_all_problems_and_status_json_follows_the_spec() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let mut ep = episode("ep1");
    set(&mut ep, "/steps/0/frontiers/1/id", json!("A"));
    set(&mut ep, "/steps/1/frontiers/0/confidence", json!(0));
    let run = write_run(&tmp.path().join("bad"), &run_json(), &[("ep1", &ep)]);
    let (code, out, err) = cli(&data, &["import", run.to_str().unwrap()]);
    assert_ne!(code, 0);
    assert!(out.is_empty(), "{out}");
    assert!(
        err.contains("the run was refused and nothing was imported: 2 problems found"),
        "{err}"
    );
    assert!(
        err.contains(
            "episodes/ep1/episode.json: steps[0].frontiers[1].id: \"A\" is used twice in this step"
        ),
        "{err}"
    );
    assert!(
        err.contains(
            "episodes/ep1/episode.json: steps[1].frontiers[0].confidence: must be in (0, 1], got 0"
        ),
        "{err}"
    );

    let (code, out, _) = cli(&data, &["status", "--json"]);
    assert_eq!(code, 0);
    assert_eq!(
        out.trim(),
        r#"{"runs":0,"episodes":0,"steps":0,"frontiers":0,"images":0,"annotators":0,"labels":0,"steps_done":0,"steps_partial":0,"steps_untouched":0}"#
    );

    let good = episode("ep1");
    let run = write_run(&tmp.path().join("good"), &run_json(), &[("ep1", &good)]);
    let (code, out, err) = cli(&data, &["import", run.to_str().unwrap(), "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["episodes_new"], 1);
    assert_eq!(v["frontiers"], 5);
    let (_, out, _) = cli(&data, &["status", "--json"]);
    let v: Value = serde_json::from_str(&out).unwrap();
    // The keys, in the order `status` prints them.
    let keys = [
        "runs",
        "episodes",
        "steps",
        "frontiers",
        "images",
        "annotators",
        "labels",
        "steps_done",
        "steps_partial",
        "steps_untouched",
    ];
    let at: Vec<usize> = keys
        .iter()
        .map(|k| {
            out.find(&format!("\"{k}\":"))
                .unwrap_or_else(|| panic!("{k} missing"))
        })
        .collect();
    assert!(at.windows(2).all(|w| w[0] < w[1]), "{out}");
    assert_eq!(v.as_object().unwrap().len(), keys.len());
    assert_eq!(
        (v["steps"].as_i64(), v["steps_untouched"].as_i64()),
        (Some(2), Some(2))
    );
}

#[tokio::test]
async fn status_counts_done_partial_and_untouched_steps() {
    let t = fresh_data().await;
    let a = episode("ep1");
    let run = write_run(&t.dir.path().join("st"), &run_json(), &[("ep1", &a)]);
    import_run(&t.store, &run, &Options::default())
        .await
        .unwrap();
    for (name, role) in [
        ("ana", "annotator"),
        ("ben", "annotator"),
        ("root", "admin"),
    ] {
        t.store.raw_execute("INSERT INTO annotators (name, role, token_sha256, created_at_ms) VALUES (?, ?, ?, 0)", (name, role, format!("hash-{name}")))
        .await
        .unwrap();
    }
    // ana labels every frontier of both steps; ben all of step 0 and one frontier of step 1.
    t.store
        .raw_execute(
            "INSERT INTO labels (frontier_id, annotator_id, label, updated_at_ms)
         SELECT f.id, a.id, 'bad', 0 FROM frontiers f JOIN steps s ON s.id = f.step_id, annotators a
          WHERE a.name = 'ana' OR (a.name = 'ben' AND (s.step = 0 OR f.position = 0))",
            (),
        )
        .await
        .unwrap();
    let st = t.store.status(2).await.unwrap();
    assert_eq!(st.annotators, 2);
    assert_eq!(st.labels, 5 + 3);
    assert_eq!(
        (st.steps_done, st.steps_partial, st.steps_untouched),
        (1, 1, 0)
    );
    let st1 = t.store.status(1).await.unwrap();
    assert_eq!(
        (st1.steps_done, st1.steps_partial, st1.steps_untouched),
        (2, 0, 0)
    );
}

// ---------------------------------------------------------------------------------------------
// Identity and behaviour fields (docs: run folder format): `key` per frontier, `chosen` per step.

/// `episode(id)` with keys (an integer, a string, none) and `chosen` (a letter, null).
fn episode_with_identity(id: &str) -> Value {
    let mut ep = episode(id);
    set(&mut ep, "/steps/0/frontiers/0/key", json!(7));
    set(&mut ep, "/steps/0/frontiers/1/key", json!("7"));
    set(&mut ep, "/steps/0/chosen", json!("B"));
    set(&mut ep, "/steps/1/frontiers/0/key", json!(7));
    set(&mut ep, "/steps/1/chosen", Value::Null);
    ep
}

/// Per step: (step, chosen_logged, chosen, the frontiers' key_json in order).
async fn identity_rows(
    t: &TestData,
    episode_id: &str,
) -> Vec<(i64, bool, Option<String>, Vec<Option<String>>)> {
    // SQLite's booleans come back as integers.
    let steps: Vec<(i64, i64, i64, Option<String>)> = t
        .store
        .raw_rows(
            "SELECT s.id, s.step, s.chosen_logged, s.chosen FROM steps s
           JOIN episodes e ON e.id = s.episode_id WHERE e.episode_id = ? ORDER BY s.step",
            (episode_id,),
        )
        .await
        .unwrap();
    let mut out = Vec::new();
    for (id, step, logged, chosen) in steps {
        let keys: Vec<Option<String>> = t
            .store
            .raw_column(
                "SELECT key_json FROM frontiers WHERE step_id = ? ORDER BY position",
                (id,),
            )
            .await
            .unwrap();
        out.push((step, logged != 0, chosen, keys));
    }
    out
}

#[tokio::test]
async fn keys_and_chosen_are_stored_and_a_change_of_either_is_refused() {
    let t = fresh_data().await;
    let ep = episode_with_identity("ep1");
    let run = write_run(&t.dir.path().join("identity"), &run_json(), &[("ep1", &ep)]);
    let s = import_run(&t.store, &run, &Options::default())
        .await
        .unwrap();
    assert_eq!((s.episodes_new, s.episodes_identity_recorded), (1, 0));
    let some = |s: &str| Some(s.to_string());
    assert_eq!(
        identity_rows(&t, "ep1").await,
        [
            (0, true, some("B"), vec![some("7"), some("\"7\"")]),
            (1, true, None, vec![some("7"), None, None]),
        ]
    );
    // Same content again: a no-op.
    let again = import_run(&t.store, &run, &Options::default())
        .await
        .unwrap();
    assert_eq!(
        (
            again.episodes_new,
            again.episodes_unchanged,
            again.episodes_identity_recorded
        ),
        (0, 1, 0)
    );

    let before = t.store.status(2).await.unwrap();
    for (pointer, value, expected) in [
        (
            "/steps/0/frontiers/0/key",
            json!(8),
            "step 0 frontier A key: was 7, now 8",
        ),
        (
            "/steps/1/frontiers/1/key",
            json!(3),
            "step 1 frontier B key: was absent, now 3",
        ),
        (
            "/steps/0/chosen",
            json!("A"),
            "step 0 chosen: was \"B\", now \"A\"",
        ),
        (
            "/steps/1/chosen",
            json!("C"),
            "step 1 chosen: was null, now \"C\"",
        ),
    ] {
        let mut changed = episode_with_identity("ep1");
        set(&mut changed, pointer, value);
        std::fs::write(run.join("episodes/ep1/episode.json"), changed.to_string()).unwrap();
        let found = problems(&t, &run).await;
        assert_eq!(found.len(), 1, "{found:#?}");
        assert!(
            found[0].contains("was imported before with different content"),
            "{}",
            found[0]
        );
        assert!(found[0].contains(expected), "{pointer}: {}", found[0]);
    }
    // Dropping the fields is a change too.
    let mut dropped = episode_with_identity("ep1");
    remove(&mut dropped, "/steps/0/chosen");
    std::fs::write(run.join("episodes/ep1/episode.json"), dropped.to_string()).unwrap();
    let found = problems(&t, &run).await;
    assert!(
        found[0].contains("step 0 chosen: was \"B\", now absent"),
        "{}",
        found[0]
    );
    assert_eq!(t.store.status(2).await.unwrap(), before);
    assert_eq!(identity_rows(&t, "ep1").await[0].2.as_deref(), Some("B"));
}

#[tokio::test]
async fn runs_imported_before_keys_were_read_stay_a_no_op_and_gain_their_keys() {
    use ptp_calib::provenance::Clock;
    let t = fresh_data().await;
    // An import by an earlier build: before migration 0005, and the identity fields of the
    // files were not read (here: not written). Its content hash is the one it had then.
    let long_ago = Options {
        clock: Clock::Fixed(1_600_000_000_000),
        ..Options::default()
    };
    let plain = episode("ep1");
    let run = write_run(
        &t.dir.path().join("legacy"),
        &run_json(),
        &[("ep1", &plain)],
    );
    import_run(&t.store, &run, &long_ago).await.unwrap();
    let st = t.store.status(2).await.unwrap();
    let sha = |t: &TestData| {
        let store = t.store.clone();
        async move {
            store
                .raw_scalar::<String>(
                    "SELECT content_sha256 FROM episodes WHERE episode_id = 'ep1'",
                    (),
                )
                .await
                .unwrap()
        }
    };
    let legacy_sha = sha(&t).await;

    // The same files again: nothing happens.
    let s = import_run(&t.store, &run, &Options::default())
        .await
        .unwrap();
    assert_eq!(
        (
            s.episodes_new,
            s.episodes_unchanged,
            s.episodes_identity_recorded
        ),
        (0, 1, 0)
    );
    assert_eq!(sha(&t).await, legacy_sha);

    // The same run as logged with keys and chosen (which the earlier build ignored): not a
    // change; the fields are recorded, nothing else moves.
    let with = episode_with_identity("ep1");
    std::fs::write(run.join("episodes/ep1/episode.json"), with.to_string()).unwrap();
    let s = import_run(&t.store, &run, &Options::default())
        .await
        .unwrap();
    assert_eq!(
        (
            s.episodes_new,
            s.episodes_unchanged,
            s.episodes_identity_recorded
        ),
        (0, 1, 1)
    );
    assert_eq!(t.store.status(2).await.unwrap(), st);
    assert_eq!(identity_rows(&t, "ep1").await[0].2.as_deref(), Some("B"));
    assert_ne!(sha(&t).await, legacy_sha);
    // From now on the fields are content: the same again is a no-op, other keys are refused.
    let s = import_run(&t.store, &run, &Options::default())
        .await
        .unwrap();
    assert_eq!((s.episodes_unchanged, s.episodes_identity_recorded), (1, 0));
    let mut other = episode_with_identity("ep1");
    set(&mut other, "/steps/0/frontiers/0/key", json!(9));
    std::fs::write(run.join("episodes/ep1/episode.json"), other.to_string()).unwrap();
    assert!(problems(&t, &run).await[0].contains("step 0 frontier A key: was 7, now 9"));

    // An episode imported by this build without the fields cannot gain them: that is a change.
    let fresh = write_run(
        &t.dir.path().join("recent"),
        &run_json(),
        &[("ep2", &episode("ep2"))],
    );
    import_run(&t.store, &fresh, &Options::default())
        .await
        .unwrap();
    std::fs::write(
        fresh.join("episodes/ep2/episode.json"),
        episode_with_identity("ep2").to_string(),
    )
    .unwrap();
    let found = problems(&t, &fresh).await;
    assert!(
        found[0].contains("step 0 chosen: was absent, now \"B\""),
        "{}",
        found[0]
    );
}

// ---------------------------------------------------------------------------------------------
// Distances: the core's geodesic, and rewriting them for runs imported before a rule changed.

/// A grid with frontiers on a free cell, on unknown and occupied cells beside free space, on
/// an unknown cell beside unknown space only, beside free space diagonally only, and on a free
/// cell in a walled-off pocket.
const BOUNDARY_ROWS: [&str; 4] = ["....#?", ".##.#?", "...?#.", "##?###"];
const BOUNDARY_CELLS: [[usize; 2]; 6] = [[0, 3], [2, 3], [1, 1], [0, 5], [3, 2], [2, 5]];

#[tokio::test]
async fn import_and_prune_compute_the_same_distances_frontier_cells_on_the_boundary_included() {
    let t = fresh_data().await;
    let mut ep = episode("ep1");
    let frontiers: Vec<Value> = BOUNDARY_CELLS
        .iter()
        .enumerate()
        .map(|(i, c)| {
            json!({"id": ((b'A' + i as u8) as char).to_string(), "image": "frontier/0_0.png",
                   "cell": c, "logit": -(i as f64)})
        })
        .collect();
    set(
        &mut ep,
        "/steps/1",
        json!({"step": 1, "agent": [0, 0], "occupancy": {"rows": BOUNDARY_ROWS, "resolution_m": 0.25},
               "frontiers": frontiers}),
    );
    let run = write_run(&t.dir.path().join("boundary"), &run_json(), &[("ep1", &ep)]);
    import_run(&t.store, &run, &Options::default())
        .await
        .unwrap();
    let stored: Vec<Option<f64>> = t
        .store
        .raw_column(
            "SELECT f.distance_m FROM frontiers f JOIN steps s ON s.id = f.step_id
          WHERE s.step = 1 ORDER BY f.position",
            (),
        )
        .await
        .unwrap();

    let ecdf = t.dir.path().join("ecdf.json");
    std::fs::write(
        &ecdf,
        r#"{"format":"ptp-ecdf","version":1,"n":2,"scores":[0.1,0.2],"source":{}}"#,
    )
    .unwrap();
    let line = json!({"step": 1, "agent": [0, 0],
        "occupancy": {"rows": BOUNDARY_ROWS, "resolution_m": 0.25},
        "frontiers": BOUNDARY_CELLS.iter().enumerate()
            .map(|(i, c)| json!({"id": format!("F{i}"), "cell": c, "logit": -(i as f64)}))
            .collect::<Vec<_>>()});
    let mut child = std::process::Command::new(bin())
        .args(["prune", "--alpha", "0.5", "--ecdf"])
        .arg(&ecdf)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    use std::io::Write;
    writeln!(child.stdin.take().unwrap(), "{line}").unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let answer: Value = serde_json::from_slice(&out.stdout).unwrap();
    let pruned: Vec<Option<f64>> = answer["distances"]
        .as_array()
        .unwrap()
        .iter()
        .map(Value::as_f64)
        .collect();
    assert_eq!(stored.len(), BOUNDARY_CELLS.len());
    for (i, (a, b)) in stored.iter().zip(&pruned).enumerate() {
        match (a, b) {
            (Some(a), Some(b)) => assert!((a - b).abs() < 1e-12, "frontier {i}: {a} vs {b}"),
            _ => assert_eq!(a, b, "frontier {i}: import {a:?}, prune {b:?}"),
        }
    }
    // A free cell three steps along the top row: 0.75 m; the walled-off pocket: unreachable.
    assert!((stored[0].unwrap() - 0.75).abs() < 1e-12, "{stored:?}");
    assert_eq!(stored[5], None);
}

#[tokio::test]
async fn recompute_distances_rewrites_computed_distances_only_and_keeps_every_label() {
    let t = fresh_data().await;
    let run = write_run(
        &t.dir.path().join("recompute"),
        &run_json(),
        &[("ep1", &episode("ep1"))],
    );
    import_run(&t.store, &run, &Options::default())
        .await
        .unwrap();
    type Row = (i64, Option<f64>, Option<String>);
    let distances = || async {
        t.store
            .raw_rows::<Row>(
                "SELECT id, distance_m, distance_source FROM frontiers ORDER BY id",
                (),
            )
            .await
            .unwrap()
    };
    let right = distances().await;
    // Labels of an annotator, which no distance rewrite may touch.
    let ana = t
        .store
        .create_account("ana", ptp_calib::store::Role::Annotator)
        .await
        .unwrap();
    let ana = t.store.account_by_token(&ana).await.unwrap().unwrap().id;
    t.store
        .raw_execute(
            "INSERT INTO labels (frontier_id, annotator_id, label, updated_at_ms)
         SELECT id, ?, 'bad', 1 FROM frontiers",
            (ana,),
        )
        .await
        .unwrap();
    // As if an earlier rule had stored other distances.
    t.store.raw_execute("UPDATE frontiers SET distance_m = 99 WHERE distance_source = 'computed' AND distance_m IS NOT NULL", ()).await
    .unwrap();
    let stale = distances().await;
    let labels = |store: ptp_calib::store::Store| async move {
        store
            .raw_rows::<(i64, i64, String)>(
                "SELECT frontier_id, annotator_id, label FROM labels ORDER BY frontier_id",
                (),
            )
            .await
            .unwrap()
    };
    let labels_before = labels(t.store.clone()).await;
    let data = t.data.root().to_path_buf();

    // A plain re-import is a no-op: stored distances stay as they are.
    let (code, out, err) = cli(&data, &["import", run.to_str().unwrap(), "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(
        (
            v["episodes_unchanged"].as_u64(),
            v["distances_recomputed"].as_u64()
        ),
        (Some(1), Some(0))
    );
    assert_eq!(distances().await, stale);

    // --recompute-distances rewrites the computed ones, the logged one stays.
    let (code, out, err) = cli(
        &data,
        &[
            "import",
            run.to_str().unwrap(),
            "--recompute-distances",
            "--json",
        ],
    );
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["distances_recomputed"], 3, "{v}");
    assert_eq!(v["episodes_new"], 0);
    assert_eq!(distances().await, right);
    assert!(
        right
            .iter()
            .any(|r| r.2.as_deref() == Some("logged") && r.1 == Some(3.4))
    );
    assert_eq!(labels(t.store.clone()).await, labels_before);
    let (code, out, _) = cli(
        &data,
        &[
            "import",
            run.to_str().unwrap(),
            "--recompute-distances",
            "--json",
        ],
    );
    assert_eq!(code, 0);
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["distances_recomputed"], 0, "{v}");
}

// ---------------------------------------------------------------------------------------------
// The schema's constraints: every value that would break one is refused by the reader, naming
// its field; no raw database error reaches a user of `import`.

#[test]
fn sentinel_logits_import_with_the_smallest_positive_score() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let mut ep = episode("ep1");
    set(&mut ep, "/steps/0/frontiers/0/logit", json!(0));
    set(&mut ep, "/steps/0/frontiers/1/logit", json!(-1000));
    // A confidence so small that c / max c is subnormal is clamped the same way.
    set(&mut ep, "/steps/1/frontiers/2/confidence", json!(1e-320));
    let run = write_run(&tmp.path().join("sentinel"), &run_json(), &[("ep1", &ep)]);
    let (code, out, err) = cli(&data, &["import", run.to_str().unwrap(), "--json"]);
    assert_eq!(code, 0, "{err}");
    assert!(!err.contains("constraint"), "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["frontiers"], 5);
    let scores: Vec<f64> = tokio::runtime::Runtime::new().unwrap().block_on(async {
        let store = ptp_calib::store::Store::open(&ptp_calib::store::DataDir::new(&data))
            .await
            .unwrap();
        store
            .raw_column(
                "SELECT f.score FROM frontiers f JOIN steps s ON s.id = f.step_id ORDER BY s.step, f.position",
                (),
            )
            .await
        .unwrap()
    });
    assert_eq!(
        scores,
        [1.0, f64::MIN_POSITIVE, 1.0, 0.5, f64::MIN_POSITIVE],
        "logits 0 and -1000, then confidences 0.6, 0.3, 1e-320"
    );
}

#[tokio::test]
async fn concurrent_imports_of_one_run_take_turns_and_lose_no_file() {
    // Without the import lock two imports raced for runs.name / episodes.episode_id (a raw
    // UNIQUE error) and the loser removed image files the winner's rows pointed to.
    let t = fresh_data().await;
    let run = write_run(
        &t.dir.path().join("race"),
        &run_json(),
        &[("ep1", &episode("ep1")), ("ep2", &episode("ep2"))],
    );
    let o = Options::default();
    let go = || import_run(&t.store, &run, &o);
    let (a, b, c, d) = tokio::join!(go(), go(), go(), go());
    let mut news = Vec::new();
    for r in [a, b, c, d] {
        let s = r.unwrap_or_else(|e| panic!("{e:#}"));
        news.push((s.episodes_new, s.episodes_unchanged));
    }
    news.sort();
    assert_eq!(news, [(0, 2), (0, 2), (0, 2), (2, 0)]);
    let st = t.store.status(2).await.unwrap();
    assert_eq!((st.runs, st.episodes, st.steps), (1, 2, 4));
    let (code, out, err) = cli(t.data.root(), &["check"]);
    assert_eq!(code, 0, "{out}{err}");
}

#[tokio::test]
async fn a_unique_violation_at_write_is_reported_in_words() {
    // What is left if two writers still meet (e.g. an import lock the file system does not
    // honour): the second write of one run is refused in words, never as a database error.
    use ptp_calib::store::import::{ImportWrite, RunRow, write};
    let t = fresh_data().await;
    let run = RunRow {
        name: "twice".into(),
        source: None,
        dataset: None,
        notes: None,
        run_json_sha256: "x".into(),
    };
    let episodes = [(
        ptp_calib::store::import::EpisodeRecord {
            episode_id: "e".into(),
            scene_id: None,
            question: "q".into(),
            answer: None,
            category: None,
            steps: vec![],
        },
        "sha".to_string(),
    )];
    let w = ImportWrite {
        run: &run,
        existing_run: None,
        imported_at_ms: 1,
        images: &[],
        episodes: &episodes,
        identities: &[],
        distances: &[],
    };
    write(&t.store, &w).await.unwrap();
    let e = write(&t.store, &w).await.unwrap_err();
    let text = format!("{e:#}");
    assert!(
        text.contains("another import stored run \"twice\""),
        "{text}"
    );
    assert!(!text.contains("constraint"), "{text}");
}
