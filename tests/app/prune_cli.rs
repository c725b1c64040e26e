//! The `prune` and `ecdf build` command lines on the JSON Lines contract (docs: prune).

use crate::helpers::bin;
use std::io::Write;
use std::path::Path;
use std::process::{Command, Stdio};

fn write_ecdf(dir: &Path, scores: &[f64]) -> std::path::PathBuf {
    let p = dir.join("ecdf.json");
    let json = serde_json::json!({"format": "ptp-ecdf", "version": 1, "n": scores.len(), "scores": scores, "source": {}});
    std::fs::write(&p, json.to_string()).unwrap();
    p
}

fn prune(ecdf: &Path, alpha: &str, extra: &[&str], stdin: &str) -> (i32, String, String) {
    let mut child = Command::new(bin())
        .args(["prune", "--ecdf"])
        .arg(ecdf)
        .args(["--alpha", alpha])
        .args(extra)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Feed stdin from another thread: with big inputs the child's answers fill the stdout pipe
    // while we are still writing.
    let mut pipe = child.stdin.take().unwrap();
    let input = stdin.as_bytes().to_vec();
    let feeder = std::thread::spawn(move || {
        let _ = pipe.write_all(&input); // the child may stop reading at a malformed line
    });
    let out = child.wait_with_output().unwrap();
    feeder.join().unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8(out.stdout).unwrap(),
        String::from_utf8(out.stderr).unwrap(),
    )
}

#[test]
fn answers_each_line_in_order_with_echoed_step() {
    let dir = tempfile::tempdir().unwrap();
    let ecdf = write_ecdf(dir.path(), &[0.05, 0.1, 0.2, 0.3]);
    let input = concat!(
        r#"{"step": {"episode": "e1", "t": 3}, "frontiers": [{"id": "A", "confidence": 0.6, "distance_m": 4.0}, {"id": "B", "confidence": 0.3, "distance_m": 1.0}, {"id": "C", "confidence": 0.06, "distance_m": 0.5}]}"#,
        "\n\n",
        r#"{"step": 2, "frontiers": [{"id": "A", "logit": 0.0, "cell": [0, 3]}, {"id": "B", "logit": -9.0, "cell": [2, 0]}], "occupancy": {"rows": ["....", ".##.", "...?"], "resolution_m": 0.5}, "agent": [0, 0]}"#,
        "\n"
    );
    let (code, out, err) = prune(&ecdf, "0.5", &[], input);
    assert_eq!(code, 0, "{err}");
    let lines: Vec<serde_json::Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 2);
    let a = &lines[0];
    assert_eq!(a["step"], serde_json::json!({"episode": "e1", "t": 3}));
    assert_eq!(a["confidences"], serde_json::json!([0.6, 0.3, 0.06]));
    assert_eq!(a["scores"], serde_json::json!([1.0, 0.5, 0.1]));
    assert_eq!(a["p_values"], serde_json::json!([0.2, 0.2, 0.6]));
    assert_eq!(a["kept"], serde_json::json!(["A", "B", "C"]));
    assert_eq!(a["pruned"], serde_json::json!([]));
    assert_eq!(a["fallback"], true);
    assert_eq!(a["chosen"], "C");
    assert_eq!(a["distances"], serde_json::json!([4.0, 1.0, 0.5]));
    let b = &lines[1];
    assert_eq!(b["step"], 2);
    // A at (0,3): three steps along row 0 → 1.5 m. B at (2,0): (1,0) then (2,0) → 1.0 m.
    assert_eq!(b["distances"], serde_json::json!([1.5, 1.0]));
    // scores 1, e^-9: p = 1/5 and 5/5; α = 0.5: 0.2 ≤ 0.25 kept, 1 > 0.5 pruned
    assert_eq!(b["kept"], serde_json::json!(["A"]));
    assert_eq!(b["pruned"], serde_json::json!(["B"]));
    assert_eq!(b["chosen"], "A");
    assert_eq!(b["fallback"], false);
}

#[test]
fn on_empty_argmax_and_unreachable_gives_null() {
    let dir = tempfile::tempdir().unwrap();
    let ecdf = write_ecdf(dir.path(), &[0.05, 0.1, 0.2, 0.3]);
    let input = r#"{"frontiers": [{"id": "A", "logit": 1.0, "cell": [0, 3]}, {"id": "B", "logit": 1.0, "distance_m": 2.0}, {"id": "C", "logit": -1.0, "distance_m": 0.1}], "occupancy": {"rows": ["..#."], "resolution_m": 1}, "agent": [0, 0]}"#;
    let (code, out, err) = prune(&ecdf, "0.01", &["--on-empty", "argmax"], input);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["step"], serde_json::Value::Null);
    assert_eq!(v["fallback"], true);
    assert_eq!(v["kept"], serde_json::json!(["A", "B"]));
    assert_eq!(v["distances"], serde_json::json!([null, 2.0, 0.1]));
    assert_eq!(v["chosen"], "B");
    // Only the unreachable one kept → chosen null.
    let input = r#"{"frontiers": [{"id": "A", "logit": 1.0, "cell": [0, 3]}, {"id": "C", "logit": -1.0, "distance_m": 0.1}], "occupancy": {"rows": ["..#."], "resolution_m": 1}, "agent": [0, 0]}"#;
    let (_, out, _) = prune(&ecdf, "0.01", &["--on-empty", "argmax"], input);
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["chosen"], serde_json::Value::Null);
}

#[test]
fn malformed_lines_exit_2_naming_line_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let ecdf = write_ecdf(dir.path(), &[0.5]);
    let good = r#"{"frontiers": [{"id": "A", "logit": 1.0, "distance_m": 1.0}]}"#;
    let cases: &[(&str, &str)] = &[
        (
            r#"{"frontiers": [{"id": "A", "logit": 1.0, "distance_m": 1.0}"#,
            "invalid JSON",
        ),
        ("not json", "invalid JSON"),
        (r#"{"step": 1}"#, "frontiers"),
        (
            r#"{"frontiers": []}"#,
            "frontiers: needs at least one frontier",
        ),
        (
            r#"{"frontiers": [{"logit": 1.0, "distance_m": 1.0}]}"#,
            "frontiers[0]: missing field `id`",
        ),
        (
            r#"{"frontiers": [{"id": "A", "distance_m": 1.0}]}"#,
            "frontiers[0]: needs exactly one of logit, confidence",
        ),
        (
            r#"{"frontiers": [{"id": "A", "logit": 1, "confidence": 0.5, "distance_m": 1.0}]}"#,
            "frontiers[0]: needs exactly one of logit, confidence",
        ),
        (
            r#"{"frontiers": [{"id": "A", "logit": "high", "distance_m": 1.0}]}"#,
            "frontiers[0].logit",
        ),
        (
            r#"{"frontiers": [{"id": "A", "confidence": 0, "distance_m": 1.0}]}"#,
            "frontiers[0].confidence: must be in (0, 1]",
        ),
        (
            r#"{"frontiers": [{"id": "A", "confidence": 1.5, "distance_m": 1.0}]}"#,
            "frontiers[0].confidence: must be in (0, 1]",
        ),
        (
            r#"{"frontiers": [{"id": "A", "logit": 1.0, "distance_m": -1}]}"#,
            "frontiers[0].distance_m: must be ≥ 0",
        ),
        (
            r#"{"frontiers": [{"id": "A", "logit": 1.0}]}"#,
            "frontiers[0]: needs distance_m or cell",
        ),
        (
            r#"{"frontiers": [{"id": "A", "logit": 1.0, "distance_m": 1}, {"id": "A", "logit": 2.0, "distance_m": 1}]}"#,
            "frontiers[1].id: duplicate id",
        ),
        (
            r#"{"frontiers": [{"id": "A", "logit": 1.0, "distance_m": 1}, {"id": "B", "confidence": 0.2, "distance_m": 1}]}"#,
            "frontiers[1]: mixes logit and confidence",
        ),
        (
            r#"{"frontiers": [{"id": "A", "logit": 1.0, "cell": [0, 0]}]}"#,
            "occupancy: needed",
        ),
        (
            r#"{"frontiers": [{"id": "A", "logit": 1.0, "cell": [0, 0]}], "occupancy": {"rows": [".."], "resolution_m": 1}}"#,
            "agent: needed",
        ),
        (
            r#"{"frontiers": [{"id": "A", "logit": 1.0, "cell": [5, 0]}], "occupancy": {"rows": [".."], "resolution_m": 1}, "agent": [0, 0]}"#,
            "frontiers[0].cell: [5, 0] is outside the 1×2 grid",
        ),
        (
            r#"{"frontiers": [{"id": "A", "logit": 1.0, "cell": [0, 0]}], "occupancy": {"rows": [".."], "resolution_m": 1}, "agent": [3, 0]}"#,
            "agent: [3, 0] is outside",
        ),
        (
            r#"{"frontiers": [{"id": "A", "logit": 1.0, "cell": [0, 0]}], "occupancy": {"rows": ["..", "."], "resolution_m": 1}, "agent": [0, 0]}"#,
            "occupancy: rows[1]",
        ),
        (
            r#"{"frontiers": [{"id": "A", "logit": 1.0, "cell": [0, 0]}], "occupancy": {"rows": [".x"], "resolution_m": 1}, "agent": [0, 0]}"#,
            "occupancy: rows[0]: column 1",
        ),
        (
            r#"{"frontiers": [{"id": "A", "logit": 1.0, "cell": [0, 0]}], "occupancy": {"rows": [".."], "resolution_m": 0}, "agent": [0, 0]}"#,
            "occupancy.resolution_m",
        ),
        (
            r#"{"frontiers": [{"id": "A", "logit": 1.0, "cell": [0, 0]}], "occupancy": {"resolution_m": 1}, "agent": [0, 0]}"#,
            "occupancy: needs exactly one of rows, image",
        ),
        (
            r#"{"frontiers": [{"id": "A", "logit": 1.0, "cell": [0, 0]}], "occupancy": {"image": "missing.png", "resolution_m": 1}, "agent": [0, 0]}"#,
            "occupancy.image: cannot read",
        ),
        (
            r#"{"frontiers": [{"id": "A", "logit": 1e999, "distance_m": 1.0}]}"#,
            "frontiers[0].logit",
        ),
    ];
    for (bad, needle) in cases {
        let input = format!("{good}\n{good}\n{bad}\n{good}\n");
        let (code, out, err) = prune(&ecdf, "0.5", &[], &input);
        assert_eq!(code, 2, "{bad}: {err}");
        assert!(err.contains("line 3: "), "{bad}: {err}");
        assert!(err.contains(needle), "{bad}: wanted {needle:?} in {err}");
        // The lines before the bad one were answered.
        assert_eq!(out.lines().count(), 2, "{bad}");
    }
}

#[test]
fn alpha_out_of_range_and_bad_ecdf_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let ecdf = write_ecdf(dir.path(), &[0.5]);
    for a in ["0", "1.5", "-0.1", "nan", "x"] {
        let (code, _, err) = prune(&ecdf, a, &[], "");
        assert_ne!(code, 0, "alpha {a}");
        assert!(err.contains("alpha"), "{a}: {err}");
    }
    let (code, _, _) = prune(&ecdf, "1", &[], "");
    assert_eq!(code, 0);
    let bad = dir.path().join("bad.json");
    std::fs::write(
        &bad,
        r#"{"format":"ptp-ecdf","version":1,"n":2,"scores":[0.7,0.2]}"#,
    )
    .unwrap();
    let (code, _, err) = prune(&bad, "0.5", &[], "");
    assert_eq!(code, 2);
    assert!(err.contains("bad.json") && err.contains("sorted"), "{err}");
}

#[test]
fn occupancy_png_form() {
    let dir = tempfile::tempdir().unwrap();
    let ecdf = write_ecdf(dir.path(), &[0.5]);
    // 1 × 4 grey grid: free, free, occupied, free
    let img = image::GrayImage::from_raw(4, 1, vec![255, 255, 0, 255]).unwrap();
    img.save(dir.path().join("occ.png")).unwrap();
    let bad = image::GrayImage::from_raw(2, 1, vec![255, 37]).unwrap();
    bad.save(dir.path().join("bad.png")).unwrap();
    let line = |name: &str| {
        format!(
            r#"{{"frontiers": [{{"id": "A", "logit": 1.0, "cell": [0, 1]}}, {{"id": "B", "logit": 1.0, "cell": [0, 3]}}], "occupancy": {{"image": "{}", "resolution_m": 0.1}}, "agent": [0, 0]}}"#,
            dir.path().join(name).display()
        )
    };
    let (code, out, err) = prune(&ecdf, "0.5", &[], &line("occ.png"));
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["distances"], serde_json::json!([0.1, null]));
    let (code, _, err) = prune(&ecdf, "0.5", &[], &line("bad.png"));
    assert_eq!(code, 2);
    assert!(err.contains("grey value 37"), "{err}");
}

#[test]
fn ecdf_build_from_list_and_csv() {
    let dir = tempfile::tempdir().unwrap();
    let list = dir.path().join("scores.txt");
    std::fs::write(&list, "0.3\n0.1\n\n0.2\n").unwrap();
    let out = dir.path().join("e.json");
    let st = Command::new(bin())
        .args(["ecdf", "build", "--scores"])
        .arg(&list)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let (e, a) =
        ptp_calib::calib::ecdf::Ecdf::from_artifact_json(&std::fs::read_to_string(&out).unwrap())
            .unwrap();
    assert_eq!(e.scores(), &[0.1, 0.2, 0.3]);
    assert_eq!(
        a.source["tool"],
        format!("ptp-calib {}", env!("CARGO_PKG_VERSION"))
    );

    let csv = dir.path().join("pool.csv");
    std::fs::write(
        &csv,
        "episode_id,step,frontier,score,category\ne1,0,A,0.4,x\ne1,0,B,0.25,x\n",
    )
    .unwrap();
    let out2 = dir.path().join("e2.json");
    let st = Command::new(bin())
        .args(["ecdf", "build", "--scores"])
        .arg(&csv)
        .arg("--out")
        .arg(&out2)
        .output()
        .unwrap();
    assert!(st.status.success());
    let (e, _) =
        ptp_calib::calib::ecdf::Ecdf::from_artifact_json(&std::fs::read_to_string(&out2).unwrap())
            .unwrap();
    assert_eq!(e.scores(), &[0.25, 0.4]);

    for (text, needle) in [
        ("0.3\nabc\n", ":2: \"abc\" is not a number"),
        ("0.3\n1.5\n", ":2: score 1.5 is outside (0, 1]"),
        ("0.3\n0\n", ":2: score 0 is outside"),
        ("", "no scores"),
        ("a,b\n1,2\n", "no `score` column"),
        ("id,score\nx,0.5\ny,zz\n", ":3: \"zz\" is not a number"),
    ] {
        let f = dir.path().join("in.txt");
        std::fs::write(&f, text).unwrap();
        let dest = dir.path().join("never.json");
        let st = Command::new(bin())
            .args(["ecdf", "build", "--scores"])
            .arg(&f)
            .arg("--out")
            .arg(&dest)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&st.stderr);
        assert!(!st.status.success());
        assert!(err.contains(needle), "{text:?}: {err}");
        assert!(!dest.exists());
    }
}

#[test]
fn line_endings_a_missing_final_newline_long_lines_and_bad_utf8() {
    let dir = tempfile::tempdir().unwrap();
    let ecdf = write_ecdf(dir.path(), &[0.5]);
    let good = r#"{"frontiers": [{"id": "A", "logit": 1.0, "distance_m": 1.0}]}"#;
    // CRLF endings and no newline after the last line.
    let (code, out, err) = prune(&ecdf, "0.5", &[], &format!("{good}\r\n{good}\r\n{good}"));
    assert_eq!(code, 0, "{err}");
    assert_eq!(out.lines().count(), 3);
    // A line longer than the 1 MiB read block (a long echoed step value).
    let long = format!(
        r#"{{"step": "{}", "frontiers": [{{"id": "A", "logit": 1.0, "distance_m": 1.0}}]}}"#,
        "x".repeat(3 << 20)
    );
    let (code, out, err) = prune(&ecdf, "0.5", &[], &format!("{good}\n{long}\n{good}\n"));
    assert_eq!(code, 0, "{err}");
    let lines: Vec<&str> = out.lines().collect();
    assert_eq!(lines.len(), 3);
    assert!(lines[1].len() > 3 << 20);
    // Invalid UTF-8 names its line.
    let mut child = Command::new(bin())
        .args(["prune", "--alpha", "0.5", "--ecdf"])
        .arg(&ecdf)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut bytes = format!("{good}\n").into_bytes();
    bytes.extend_from_slice(b"{\"step\": \"\xff\"}\n");
    child.stdin.take().unwrap().write_all(&bytes).unwrap();
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("line 2: invalid UTF-8"));
    assert_eq!(String::from_utf8(o.stdout).unwrap().lines().count(), 1);
}

#[test]
fn many_blocks_keep_their_order_and_stop_at_the_first_bad_line() {
    let dir = tempfile::tempdir().unwrap();
    let ecdf = write_ecdf(dir.path(), &[0.2, 0.5]);
    let mut input = String::new();
    let n = 60_000; // several 1 MiB blocks, spread over the workers
    for i in 0..n {
        input.push_str(&format!(
            "{{\"step\": {i}, \"frontiers\": [{{\"id\": \"A\", \"logit\": {}, \"distance_m\": 1.0}}, {{\"id\": \"B\", \"logit\": 0.5, \"distance_m\": 2.0}}]}}\n",
            (i % 7) as f64 / 3.0
        ));
    }
    let (code, out, err) = prune(&ecdf, "0.5", &[], &input);
    assert_eq!(code, 0, "{err}");
    let steps: Vec<i64> = out
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_i64()
                .unwrap()
        })
        .collect();
    assert_eq!(steps, (0..n as i64).collect::<Vec<_>>());
    // A bad line deep in the stream: everything before it answered, in order, nothing after.
    let bad_at = 45_123;
    let mut lines: Vec<&str> = input.lines().collect();
    lines[bad_at] = r#"{"frontiers": [{"id": "A", "confidence": 2.0, "distance_m": 1.0}]}"#;
    let (code, out, err) = prune(&ecdf, "0.5", &[], &(lines.join("\n") + "\n"));
    assert_eq!(code, 2);
    assert!(
        err.contains(&format!("line {}: frontiers[0].confidence", bad_at + 1)),
        "{err}"
    );
    assert_eq!(out.lines().count(), bad_at);
    assert!(
        out.lines()
            .last()
            .unwrap()
            .contains(&format!("\"step\":{}", bad_at - 1))
    );
}

#[test]
fn sentinel_logit_scores_the_smallest_normal_double() {
    let dir = tempfile::tempdir().unwrap();
    let ecdf = write_ecdf(dir.path(), &[0.05, 0.1, 0.2, 0.3]);
    // A logger marks "no answer" with -1e4: exp(-1e4 - 3) underflows to 0 unless clamped.
    let input = r#"{"step": 1, "frontiers": [{"id": "A", "logit": 3.0, "distance_m": 2.0}, {"id": "B", "logit": -1e4, "distance_m": 1.0}, {"id": "C", "logit": -740, "distance_m": 3.0}]}"#;
    let (code, out, err) = prune(&ecdf, "1", &[], input);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let scores: Vec<f64> = v["scores"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_f64().unwrap())
        .collect();
    assert_eq!(scores, vec![1.0, f64::MIN_POSITIVE, f64::MIN_POSITIVE]);
    assert!(scores.iter().all(|s| *s > 0.0 && *s <= 1.0));
    // Below the whole pool: p = 1, pruned; the argmax (p = 0.2 ≤ 1/3) is kept and chosen.
    assert_eq!(v["p_values"], serde_json::json!([0.2, 1.0, 1.0]));
    assert_eq!(v["kept"], serde_json::json!(["A"]));
    assert_eq!(v["chosen"], "A");
    // The confidence of a sentinel is 0 as softmax says; only the score is clamped.
    assert_eq!(v["confidences"][1], 0.0);
}

#[test]
fn frontier_on_an_unknown_cell_is_reached_from_its_free_neighbour() {
    let dir = tempfile::tempdir().unwrap();
    let ecdf = write_ecdf(dir.path(), &[0.05, 0.1, 0.2, 0.3]);
    // Row 0 "...?", row 1 "...#", row 2 "?#??". A on the unknown (0, 3): from (0, 2) (cost 2)
    // + 1. B on the wall (1, 3): from (1, 2) (1 + √2) + 1, or from (0, 2) + √2, the same.
    // C on the unknown (2, 3): its only free neighbour is the diagonal (1, 2), and both cells
    // that step cuts past are blocked: no corner rule on the last step, 1 + √2 + √2.
    // D on the unknown (2, 0): from (1, 0) + 1.
    let input = r#"{"frontiers": [{"id": "A", "logit": 1.0, "cell": [0, 3]}, {"id": "B", "logit": 1.0, "cell": [1, 3]}, {"id": "C", "logit": 1.0, "cell": [2, 3]}, {"id": "D", "logit": 1.0, "cell": [2, 0]}], "occupancy": {"rows": ["...?", "...#", "?#??"], "resolution_m": 0.5}, "agent": [0, 0]}"#;
    let (code, out, err) = prune(&ecdf, "0.5", &[], input);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let r2 = std::f64::consts::SQRT_2;
    assert_eq!(
        v["distances"],
        serde_json::json!([
            3.0 * 0.5,
            (2.0 + r2) * 0.5,
            (1.0 + 2.0 * r2) * 0.5,
            2.0 * 0.5
        ])
    );
    assert_eq!(v["chosen"], "D");
    // A pocket: nothing free and reachable around the frontier.
    let input = r#"{"frontiers": [{"id": "A", "logit": 1.0, "cell": [0, 3]}], "occupancy": {"rows": ["..#?", "..##"], "resolution_m": 1}, "agent": [0, 0]}"#;
    let (code, out, err) = prune(&ecdf, "0.5", &[], input);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["distances"], serde_json::json!([null]));
    assert_eq!(v["chosen"], serde_json::Value::Null);
}

fn frontiers_json(k: usize, dup_at: Option<usize>) -> String {
    let fs: Vec<serde_json::Value> = (0..k)
        .map(|i| {
            let id = if Some(i) == dup_at {
                "F0".to_string()
            } else {
                format!("F{i}")
            };
            serde_json::json!({"id": id, "logit": (i % 7) as f64, "distance_m": 1.0 + i as f64})
        })
        .collect();
    serde_json::json!({"step": k, "frontiers": fs}).to_string()
}

#[test]
fn frontier_count_and_duplicates_are_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let ecdf = write_ecdf(dir.path(), &[0.05, 0.1, 0.2, 0.3]);
    let (code, out, err) = prune(&ecdf, "0.5", &[], &frontiers_json(256, None));
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["scores"].as_array().unwrap().len(), 256);
    for k in [257, 1_000_000] {
        let line = format!("{}\n{}\n", frontiers_json(3, None), frontiers_json(k, None));
        let (code, out, err) = prune(&ecdf, "0.5", &[], &line);
        assert_eq!(code, 2, "{k}");
        assert!(
            err.contains("line 2: frontiers: more than 256 frontiers in one step"),
            "{k}: {err}"
        );
        assert_eq!(out.lines().count(), 1);
    }
    // A duplicate late in a large step is found (a hash set, not all pairs).
    let (code, _, err) = prune(&ecdf, "0.5", &[], &frontiers_json(200, Some(199)));
    assert_eq!(code, 2);
    assert!(
        err.contains("line 1: frontiers[199].id: duplicate id \"F0\""),
        "{err}"
    );
    let (code, _, err) = prune(&ecdf, "0.5", &[], &frontiers_json(5, Some(3)));
    assert_eq!(code, 2);
    assert!(err.contains("frontiers[3].id: duplicate id"), "{err}");
}

fn nested(depth: usize) -> String {
    format!("{}1{}", "[".repeat(depth), "]".repeat(depth))
}

#[test]
fn json_nesting_depth_is_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let ecdf = write_ecdf(dir.path(), &[0.5]);
    let line = |step: &str| {
        format!(
            r#"{{"step": {step}, "frontiers": [{{"id": "A", "logit": 1.0, "distance_m": 1.0}}]}}"#
        )
    };
    // 63 levels inside the step object's 64th: echoed as given.
    let (code, out, err) = prune(&ecdf, "0.5", &[], &line(&nested(63)));
    assert_eq!(code, 0, "{err}");
    assert!(
        out.starts_with(&format!(r#"{{"step":{}"#, nested(63))),
        "{out}"
    );
    for depth in [64, 200, 1_000_000] {
        let (code, out, err) = prune(&ecdf, "0.5", &[], &line(&nested(depth)));
        assert_eq!(code, 2, "{depth}");
        assert!(
            err.contains("line 1: step: nested deeper than 64 levels"),
            "{depth}: {err}"
        );
        assert!(out.is_empty());
    }
    // Brackets inside strings do not count.
    let text = format!(r#""{}""#, "[{".repeat(500));
    let (code, _, err) = prune(&ecdf, "0.5", &[], &line(&text));
    assert_eq!(code, 0, "{err}");
    // An unknown field nested too deep is named too.
    let deep = format!(
        r#"{{"frontiers": [{{"id": "A", "logit": 1.0, "distance_m": 1.0}}], "extra": {}}}"#,
        nested(100)
    );
    let (code, _, err) = prune(&ecdf, "0.5", &[], &deep);
    assert_eq!(code, 2);
    assert!(err.contains("line 1: extra: nested deeper"), "{err}");
}

/// Import and `prune` agree on the two rules real logs need: a sentinel logit's score is the
/// clamped one (never a database constraint error), and a frontier on an unknown cell gets the
/// boundary rule's distance.
#[test]
fn import_stores_the_clamped_score_and_the_boundary_distance() {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let ep = run.join("episodes").join("e1");
    std::fs::create_dir_all(&ep).unwrap();
    std::fs::write(
        run.join("run.json"),
        r#"{"format": "ptp-run", "version": 1}"#,
    )
    .unwrap();
    for (name, c) in [("a.png", 10u8), ("b.png", 200)] {
        image::RgbImage::from_pixel(8, 8, image::Rgb([c, c, c]))
            .save(ep.join(name))
            .unwrap();
    }
    let step = serde_json::json!({"step": 0, "agent": [0, 0],
        "occupancy": {"rows": ["...?", "...?"], "resolution_m": 0.5},
        "frontiers": [{"id": "A", "image": "a.png", "logit": 3.0, "cell": [0, 3]},
                      {"id": "B", "image": "b.png", "logit": -1e4, "cell": [1, 1]}]});
    let episode =
        serde_json::json!({"episode_id": "e1", "question": "q?", "steps": [step.clone()]});
    std::fs::write(ep.join("episode.json"), episode.to_string()).unwrap();
    let data = dir.path().join("data");
    let out = Command::new(bin())
        .arg("--data")
        .arg(&data)
        .arg("import")
        .arg(&run)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rows: Vec<(String, f64, Option<f64>)> =
        tokio::runtime::Runtime::new().unwrap().block_on(async {
            let store = ptp_calib::store::Store::open(&ptp_calib::store::DataDir::new(&data))
                .await
                .unwrap();
            store
                .raw_rows(
                    "SELECT letter, score, distance_m FROM frontiers ORDER BY position",
                    (),
                )
                .await
                .unwrap()
        });
    // A on the unknown (0, 3): from (0, 2) + 1 = 3 cells; B at (1, 1): √2.
    assert_eq!(
        rows,
        vec![
            ("A".to_string(), 1.0, Some(3.0 * 0.5)),
            (
                "B".to_string(),
                f64::MIN_POSITIVE,
                Some(std::f64::consts::SQRT_2 * 0.5)
            ),
        ]
    );
    // `prune` on the same step gives the same score and distances.
    let ecdf = write_ecdf(dir.path(), &[0.05, 0.1, 0.2, 0.3]);
    let (code, out, err) = prune(&ecdf, "0.5", &[], &step.to_string());
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["scores"], serde_json::json!([1.0, f64::MIN_POSITIVE]));
    assert_eq!(
        v["distances"],
        serde_json::json!([1.5, std::f64::consts::SQRT_2 * 0.5])
    );
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig { cases: 300, ..Default::default() })]

    /// A stream of good steps (blank lines and CRLF among them) with one broken field
    /// on one line stops at that line, and the refusal names its physical line number and the
    /// field, whatever the number of workers; the lines before it are answered, in order.
    /// Mutation checked: a block's answers written in reverse fails it.
    #[test]
    fn a_broken_line_is_named_by_number_and_field(
        lines in proptest::collection::vec((0u8..4, 1usize..5), 1..120),
        bad_at in 0usize..120,
        corruption in 0usize..4,
        workers in 1usize..4,
    ) {
        use ptp_calib::calib::ecdf::Ecdf;
        use ptp_calib::calib::holm::{Alpha, OnEmpty};
        let bad_at = bad_at % lines.len();
        let mut text = String::new();
        let mut good_before = Vec::new();
        let mut expect = None;
        for (n, (shape, k)) in lines.iter().enumerate() {
            let number = n + 1;
            let frontiers: Vec<serde_json::Value> = (0..*k)
                .map(|j| serde_json::json!({"id": format!("F{j}"), "logit": j as f64, "distance_m": 1.0}))
                .collect();
            let mut step = serde_json::json!({"step": n, "frontiers": frontiers});
            if n == bad_at {
                let i = k - 1;
                let f = &mut step["frontiers"][i];
                let field = match corruption {
                    0 => { f["logit"] = "x".into(); format!("frontiers[{i}].logit") }
                    1 => { f["distance_m"] = (-2.0).into(); format!("frontiers[{i}].distance_m") }
                    2 => { f["confidence"] = 0.5.into(); format!("frontiers[{i}]") }
                    _ => { f["id"] = 7.into(); format!("frontiers[{i}].id") }
                };
                expect = Some(format!("line {number}: {field}: "));
                text.push_str(&step.to_string());
                text.push('\n');
                break;
            }
            match shape {
                0 => text.push('\n'), // a blank line: counted, not answered
                1 => { text.push_str(&step.to_string()); text.push_str("\r\n"); good_before.push(n); }
                _ => { text.push_str(&step.to_string()); text.push('\n'); good_before.push(n); }
            }
        }
        let ecdf = std::sync::Arc::new(Ecdf::from_scores(vec![0.1, 0.5, 0.9]).unwrap());
        let mut out = Vec::new();
        let e = ptp_calib::commands::prune::stream(
            ecdf,
            Alpha::new(0.5).unwrap(),
            OnEmpty::KeepAll,
            std::path::PathBuf::from("."),
            std::io::Cursor::new(text.into_bytes()),
            &mut out,
            workers,
        )
        .unwrap_err()
        .to_string();
        let expect = expect.unwrap();
        proptest::prop_assert!(e.starts_with(&expect), "{:?} does not start with {:?}", e, expect);
        // Every line before the broken one answered, in input order (each answer echoes its
        // step).
        let answered: Vec<usize> = String::from_utf8(out)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["step"].as_u64().unwrap() as usize)
            .collect();
        proptest::prop_assert_eq!(answered, good_before);
    }
}
