//! The demo dataset: deterministic, importable, and every rendered map marks every frontier.

use crate::helpers::{bin, fresh_data};
use ptp_calib::demo::write_demo;
use ptp_calib::images::render::{MARKER_RING, count_blobs};
use ptp_calib::ingest::{Options, import_run};
use std::collections::BTreeMap;
use std::path::Path;

fn tree(root: &Path) -> BTreeMap<String, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<String, Vec<u8>>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                let rel = p.strip_prefix(root).unwrap().to_string_lossy().into_owned();
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(root, root, &mut out);
    out
}

#[test]
fn same_seed_writes_identical_files_and_another_seed_does_not() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        tmp.path().join("a"),
        tmp.path().join("b"),
        tmp.path().join("c"),
    );
    write_demo(&a, 3, 42).unwrap();
    write_demo(&b, 3, 42).unwrap();
    write_demo(&c, 3, 43).unwrap();
    let (ta, tb, tc) = (tree(&a), tree(&b), tree(&c));
    assert!(ta.len() > 10, "{} files", ta.len());
    assert!(ta.contains_key("run.json"));
    assert_eq!(ta.keys().collect::<Vec<_>>(), tb.keys().collect::<Vec<_>>());
    for (k, v) in &ta {
        assert!(
            tb[k] == *v,
            "{k} differs between two runs with the same seed"
        );
    }
    assert_ne!(ta, tc);
    // A non-empty output folder is refused and left alone.
    let e = write_demo(&a, 1, 1).unwrap_err();
    assert!(e.to_string().contains("exists and is not empty"), "{e}");
    assert_eq!(tree(&a), ta);
}

#[tokio::test]
async fn demo_imports_and_every_map_marks_every_frontier() {
    let t = fresh_data().await;
    let run = t.dir.path().join("demo");
    write_demo(&run, 4, 7).unwrap();
    let s = import_run(&t.store, &run, &Options::default())
        .await
        .unwrap();
    assert_eq!(s.episodes_new, 4);
    assert!(s.steps >= 4 * 4, "{s:?}");
    assert!(s.frontiers >= s.steps * 3, "{s:?}");
    assert!(
        s.images_deduplicated > 0,
        "frontier snapshots are reused across steps"
    );
    assert_eq!(s.distances_logged, 0);
    assert!(s.distances_computed > s.frontiers * 9 / 10, "{s:?}");

    // Real OpenEQA questions and categories.
    let cats: Vec<String> = t
        .store
        .raw_column("SELECT DISTINCT category FROM episodes", ())
        .await
        .unwrap();
    let known = [
        "object recognition",
        "attribute recognition",
        "object state recognition",
        "object localization",
        "spatial understanding",
        "functional reasoning",
        "world knowledge",
    ];
    assert!(cats.iter().all(|c| known.contains(&c.as_str())), "{cats:?}");

    let maps: Vec<(String, i64)> = t
        .store
        .raw_rows(
            "SELECT s.map_sha256, COUNT(*) FROM steps s JOIN frontiers f ON f.step_id = s.id
          GROUP BY s.id ORDER BY s.id",
            (),
        )
        .await
        .unwrap();
    assert_eq!(maps.len() as u64, s.steps);
    for (sha, n) in maps {
        let img = image::load_from_memory(&std::fs::read(t.data.image_path(&sha)).unwrap())
            .unwrap()
            .to_rgb8();
        assert_eq!(count_blobs(&img, MARKER_RING, 20) as i64, n, "map {sha}");
    }
    // Snapshots are real pictures of some size, with thumbnails.
    let (w, h): (i64, i64) = t.store.raw_row("SELECT i.width, i.height FROM frontiers f JOIN images i ON i.sha256 = f.image_sha256 LIMIT 1", ())
    .await
    .unwrap();
    assert_eq!((w, h), (480, 360));
}

#[tokio::test]
async fn demo_logs_stable_keys_and_the_frontier_the_agent_went_to() {
    let t = fresh_data().await;
    let run = t.dir.path().join("demo");
    write_demo(&run, 6, 7).unwrap();
    import_run(&t.store, &run, &Options::default())
        .await
        .unwrap();
    // Every step logs `chosen`: the VLM's favourite (highest logit), where the agent walks.
    let steps: Vec<(i64, i64, Option<String>, String)> = t.store.raw_rows("SELECT s.id, s.chosen_logged, s.chosen,
                (SELECT letter FROM frontiers WHERE step_id = s.id ORDER BY logit DESC, position LIMIT 1)
           FROM steps s", ()).await
    .unwrap();
    assert!(steps.len() >= 20, "{}", steps.len());
    for (id, logged, chosen, favourite) in &steps {
        assert_eq!(*logged, 1, "step {id}");
        assert_eq!(chosen.as_deref(), Some(favourite.as_str()), "step {id}");
    }
    // Every frontier has an integer key; keys persist across steps (a frontier not yet
    // explored keeps its key) and new regions get new ones.
    let keys: Vec<(String, i64, Option<String>)> = t
        .store
        .raw_rows(
            "SELECT e.episode_id, s.step, f.key_json FROM frontiers f
           JOIN steps s ON s.id = f.step_id JOIN episodes e ON e.id = s.episode_id",
            (),
        )
        .await
        .unwrap();
    let mut steps_of: std::collections::HashMap<(String, i64), usize> = Default::default();
    for (ep, _, key) in &keys {
        let k: i64 = key
            .as_deref()
            .expect("every demo frontier has a key")
            .parse()
            .unwrap();
        *steps_of.entry((ep.clone(), k)).or_default() += 1;
    }
    let persistent = steps_of.values().filter(|&&n| n >= 2).count();
    assert!(
        persistent * 4 >= steps_of.len(),
        "{persistent} of {} keys seen in 2+ steps",
        steps_of.len()
    );
    assert!(
        steps_of.values().any(|&n| n == 1),
        "new regions get new keys"
    );
}

#[test]
fn demo_command_writes_a_run_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    std::fs::create_dir(&out).unwrap(); // an empty folder is fine
    let o = std::process::Command::new(bin())
        .args(["demo", "--episodes", "2", "--seed", "5", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(std::fs::read_dir(out.join("episodes")).unwrap().count(), 2);
    let again = std::process::Command::new(bin())
        .args(["demo", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(!again.status.success());
}

#[test]
fn simulated_vlm_favours_frontiers_towards_the_questions_room() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("demo");
    write_demo(&run, 12, 7).unwrap();
    let (mut hit, mut miss) = (Vec::new(), Vec::new());
    let (mut argmax_hit, mut steps_with_hit) = (0, 0);
    for e in std::fs::read_dir(run.join("episodes")).unwrap() {
        let dir = e.unwrap().path();
        let ep: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("episode.json")).unwrap()).unwrap();
        let truth: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join(ptp_calib::demo::TRUTH_FILE)).unwrap())
                .unwrap();
        let target = truth["target_room"].as_str().unwrap();
        for (st, tr) in ep["steps"]
            .as_array()
            .unwrap()
            .iter()
            .zip(truth["steps"].as_array().unwrap())
        {
            let logits: Vec<f64> = st["frontiers"]
                .as_array()
                .unwrap()
                .iter()
                .map(|f| f["logit"].as_f64().unwrap())
                .collect();
            let beyond: Vec<&str> = tr["beyond"]
                .as_array()
                .unwrap()
                .iter()
                .map(|b| b.as_str().unwrap())
                .collect();
            assert_eq!(logits.len(), beyond.len());
            for (z, b) in logits.iter().zip(&beyond) {
                if *b == target {
                    hit.push(*z)
                } else {
                    miss.push(*z)
                }
            }
            if beyond.contains(&target) && beyond.iter().any(|b| *b != target) {
                steps_with_hit += 1;
                let best = (0..logits.len())
                    .max_by(|&a, &b| logits[a].total_cmp(&logits[b]))
                    .unwrap();
                argmax_hit += (beyond[best] == target) as usize;
            }
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert!(
        hit.len() >= 20 && miss.len() >= 100,
        "{} / {}",
        hit.len(),
        miss.len()
    );
    let gap = mean(&hit) - mean(&miss);
    // Favoured (+2.4 on average, less the distance term) but noisy: not every step is won.
    assert!(gap > 1.5 && gap < 3.5, "gap {gap}");
    assert!(
        argmax_hit * 2 > steps_with_hit,
        "{argmax_hit} of {steps_with_hit}"
    );
    assert!(argmax_hit < steps_with_hit, "no noise at all");
}
