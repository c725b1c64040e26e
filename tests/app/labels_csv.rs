//! `labels import` / `labels export` (docs: labels CSV): round trip, history, every malformed row.

use crate::export::{Fx, build_store, policy_store};
use crate::helpers::bin;
use ptp_calib::store::labels_csv::ImportError;
use std::process::Command;

const HEADER: &str = "episode_id,step,frontier,annotator,label\n";

/// The policy store's structure without any label.
async fn blank_store() -> Fx {
    build_store(
        &[
            (
                "ep-a",
                Some("kitchen"),
                vec![vec![1.0, 1.0, 0.5, 0.3, 0.2, 0.1]],
            ),
            (
                "ep-b",
                Some("Hall / stairs"),
                vec![vec![1.0, 0.6, 0.4], vec![1.0, 0.25]],
            ),
        ],
        &[
            ("ana", "annotator"),
            ("ben", "annotator"),
            ("judy", "adjudicator"),
        ],
    )
    .await
}

async fn counts(fx: &Fx) -> (i64, i64) {
    let labels: i64 =
        fx.t.store
            .raw_scalar("SELECT COUNT(*) FROM labels", ())
            .await
            .unwrap();
    let history: i64 =
        fx.t.store
            .raw_scalar("SELECT COUNT(*) FROM label_history", ())
            .await
            .unwrap();
    (labels, history)
}

#[tokio::test]
async fn export_import_round_trip_and_history() {
    let src = policy_store().await;
    let (csv, rows) = src.t.store.labels_csv().await.unwrap();
    assert_eq!(rows, 21);
    let text = String::from_utf8(csv.clone()).unwrap();
    // Sorted by episode, step, frontier position, annotator.
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0], HEADER.trim_end());
    assert_eq!(lines[1], "ep-a,0,A,ana,bad");
    assert_eq!(lines[2], "ep-a,0,A,ben,bad");
    assert_eq!(lines[11], "ep-a,0,F,ana,bad");
    assert_eq!(lines[12], "ep-b,0,A,ana,not_bad");
    assert_eq!(lines[21], "ep-b,1,B,ben,bad");
    assert_eq!(lines.len(), 22);

    let dst = blank_store().await;
    let s = dst.t.store.import_labels(&csv).await.unwrap();
    assert_eq!((s.rows, s.inserted, s.changed, s.unchanged), (21, 21, 0, 0));
    // ben has no label for ep-a/0/F: that step stays partial for ben.
    assert_eq!(s.partial_steps, 1);
    let (again, _) = dst.t.store.labels_csv().await.unwrap();
    assert_eq!(again, csv, "export → import → export is the identity");
    let sources: Vec<(String, Option<String>, String)> = dst
        .t
        .store
        .raw_rows(
            "SELECT source, old_label, new_label FROM label_history ORDER BY id",
            (),
        )
        .await
        .unwrap();
    assert_eq!(sources.len(), 21);
    assert!(
        sources
            .iter()
            .all(|(s, old, _)| s == "import" && old.is_none())
    );

    // Importing the same file again changes nothing and writes no history.
    let s = dst.t.store.import_labels(&csv).await.unwrap();
    assert_eq!((s.inserted, s.changed, s.unchanged), (0, 0, 21));
    assert_eq!(counts(&dst).await, (21, 21));

    // One changed label: one update, one history row with old and new.
    let changed = text.replace("ep-a,0,C,ben,bad", "ep-a,0,C,ben,not_bad");
    let s = dst.t.store.import_labels(changed.as_bytes()).await.unwrap();
    assert_eq!((s.inserted, s.changed, s.unchanged), (0, 1, 20));
    assert_eq!(counts(&dst).await, (21, 22));
    let last: (String, Option<String>, String) = dst
        .t
        .store
        .raw_row(
            "SELECT source, old_label, new_label FROM label_history ORDER BY id DESC LIMIT 1",
            (),
        )
        .await
        .unwrap();
    assert_eq!(
        last,
        ("import".into(), Some("bad".into()), "not_bad".into())
    );
}

#[tokio::test]
async fn columns_in_any_order_bom_crlf_and_spaces_are_accepted() {
    let fx = blank_store().await;
    let text = "\u{feff}label,annotator,frontier,step,episode_id\r\nbad , ana,A,0,ep-a\r\nnot_bad,ben,A,0,ep-a\r\n";
    let s = fx.t.store.import_labels(text.as_bytes()).await.unwrap();
    assert_eq!(s.inserted, 2);
    let (csv, _) = fx.t.store.labels_csv().await.unwrap();
    assert_eq!(
        String::from_utf8(csv).unwrap(),
        format!("{HEADER}ep-a,0,A,ana,bad\nep-a,0,A,ben,not_bad\n")
    );
}

/// Imports `body` after a valid first row and expects a refusal naming `line` and `needle`,
/// with nothing written.
async fn refused(fx: &Fx, body: &str, line: u64, needle: &str) {
    let text = format!("{HEADER}ep-a,0,A,ana,bad\n{body}");
    let before = counts(fx).await;
    let err = fx.t.store.import_labels(text.as_bytes()).await.unwrap_err();
    let ImportError::Invalid(problems) = &err else {
        panic!("{body:?}: expected a validation error, got {err}");
    };
    assert!(
        problems
            .iter()
            .any(|p| p.line == line && p.message.contains(needle)),
        "{body:?}: expected line {line} with {needle:?}, got {err}"
    );
    assert!(err.to_string().contains(&format!("line {line}: ")), "{err}");
    assert_eq!(counts(fx).await, before, "{body:?}: nothing may be written");
}

#[tokio::test]
async fn every_malformed_row_is_refused_with_its_line() {
    let fx = blank_store().await;
    refused(&fx, "ep-z,0,A,ana,bad\n", 3, "unknown episode \"ep-z\"").await;
    refused(
        &fx,
        "ep-a,7,A,ana,bad\n",
        3,
        "episode \"ep-a\" has no step 7",
    )
    .await;
    refused(&fx, "ep-a,0,Q,ana,bad\n", 3, "has no frontier \"Q\"").await;
    refused(&fx, "ep-a,0,B,zoe,bad\n", 3, "unknown annotator \"zoe\"").await;
    refused(
        &fx,
        "ep-a,0,B,judy,bad\n",
        3,
        "adjudicator account, not an annotator",
    )
    .await;
    refused(&fx, "ep-a,0,B,ana,Bad\n", 3, "label \"Bad\" is not one of").await;
    refused(&fx, "ep-a,0,B,ana,\n", 3, "label \"\" is not one of").await;
    refused(
        &fx,
        "ep-a,x,B,ana,bad\n",
        3,
        "step \"x\" is not a step number",
    )
    .await;
    refused(
        &fx,
        "ep-a,-1,B,ana,bad\n",
        3,
        "step \"-1\" is not a step number",
    )
    .await;
    refused(&fx, "ep-a,0,B,ana\n", 3, "expected 5 fields, found 4").await;
    refused(
        &fx,
        "ep-a,0,B,ana,bad,extra\n",
        3,
        "expected 5 fields, found 6",
    )
    .await;
    refused(
        &fx,
        "ep-a,0,B,ben,bad\nep-a,0,A,ana,not_bad\n",
        4,
        "duplicate row: \"ana\" already labels frontier \"A\" of step 0 of episode \"ep-a\" on line 2",
    )
    .await;
    // Quoted fields spanning lines keep line numbers right.
    refused(&fx, "\"ep-a\",0,B,ana,\"not\nbad\"\n", 3, "is not one of").await;
    refused(
        &fx,
        "\"ep-a\",0,B,ana,\"not\nbad\"\nep-a,0,C,ana,bad\nep-a,0,D,ana,awful\n",
        6,
        "\"awful\"",
    )
    .await;
    refused(&fx, "\r\n\r\nep-a,0,C,ana,nope\r\n", 5, "\"nope\"").await;
    refused(
        &fx,
        "ep-a,0,B,ana,bad\n\nep-a,0,C,ana,worse\n",
        5,
        "\"worse\"",
    )
    .await;
    assert_eq!(counts(&fx).await, (0, 0));
}

#[tokio::test]
async fn bad_headers_and_empty_files_are_refused() {
    let fx = blank_store().await;
    let cases: [(&str, &str); 5] = [
        ("", "the file is empty"),
        (
            "episode_id,step,frontier,annotator\n",
            "no \"label\" column",
        ),
        (
            "episode_id,step,frontier,annotator,label,score\n",
            "unknown column \"score\"",
        ),
        (
            "episode,step,frontier,annotator,label\n",
            "unknown column \"episode\"",
        ),
        (
            "episode_id,step,step,frontier,annotator,label\n",
            "\"step\" appears twice",
        ),
    ];
    for (text, needle) in cases {
        let err = fx.t.store.import_labels(text.as_bytes()).await.unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains("line 1: ") && msg.contains(needle),
            "{text:?}: {msg}"
        );
    }
    // A header alone is a valid, empty import.
    let s = fx.t.store.import_labels(HEADER.as_bytes()).await.unwrap();
    assert_eq!(s.rows, 0);
}

#[tokio::test]
async fn every_problem_is_listed_in_line_order() {
    let fx = blank_store().await;
    let text = format!("{HEADER}ep-a,0,A,ana,maybe\nep-q,0,A,ana,bad\nep-a,0,A,nobody,bad\n");
    let err = fx.t.store.import_labels(text.as_bytes()).await.unwrap_err();
    let ImportError::Invalid(p) = err else {
        panic!("expected Invalid")
    };
    let lines: Vec<u64> = p.iter().map(|p| p.line).collect();
    assert_eq!(lines, vec![2, 3, 4]);
}

#[tokio::test]
async fn cli_import_and_export() {
    let fx = blank_store().await;
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.csv");
    std::fs::write(
        &good,
        format!("{HEADER}ep-b,0,B,ana,bad\nep-b,0,B,ben,bad\n"),
    )
    .unwrap();
    let bad = dir.path().join("bad.csv");
    std::fs::write(
        &bad,
        format!("{HEADER}ep-b,0,C,ana,bad\nep-b,0,C,ana,bad\n"),
    )
    .unwrap();
    let run = |args: &[&std::ffi::OsStr]| {
        let out = Command::new(bin())
            .arg("--data")
            .arg(fx.data_dir())
            .args(args)
            .output()
            .unwrap();
        (out.status.code(), String::from_utf8(out.stderr).unwrap())
    };
    let (code, err) = run(&["labels".as_ref(), "import".as_ref(), bad.as_os_str()]);
    assert_eq!(code, Some(1));
    assert!(
        err.contains("bad.csv") && err.contains("line 3: duplicate row"),
        "{err}"
    );
    let (code, err) = run(&["labels".as_ref(), "import".as_ref(), good.as_os_str()]);
    assert_eq!(code, Some(0), "{err}");
    assert!(err.contains("2 new"), "{err}");
    let out = dir.path().join("out.csv");
    let (code, err) = run(&["labels".as_ref(), "export".as_ref(), out.as_os_str()]);
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(
        std::fs::read_to_string(&out).unwrap(),
        format!("{HEADER}ep-b,0,B,ana,bad\nep-b,0,B,ben,bad\n")
    );
    // A data folder without a database is an error, not a new empty store.
    let out = Command::new(bin())
        .arg("--data")
        .arg(dir.path().join("nowhere"))
        .args(["labels", "export"])
        .arg(dir.path().join("x.csv"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(!dir.path().join("nowhere").exists());
}

/// Every cell of a CSV file, by row (header included).
fn cells(csv: &[u8]) -> Vec<Vec<String>> {
    csv::ReaderBuilder::new()
        .has_headers(false)
        .from_reader(csv)
        .records()
        .map(|r| r.unwrap().iter().map(str::to_string).collect())
        .collect()
}

/// No cell a spreadsheet would run as a formula.
fn assert_no_formula(name: &str, csv: &[u8]) {
    for row in cells(csv) {
        for c in row {
            assert!(
                !c.starts_with(['=', '+', '-', '@', '\t', '\r']),
                "{name}: formula cell {c:?}"
            );
        }
    }
}

/// Episode ids, frontier letters, names, categories and notes that a spreadsheet
/// would run as formulas are written with a leading `'` in every CSV export, numbers as they
/// are; the labels CSV reads its own export back unchanged. Mutation checked: `excluded.csv`
/// written with its cells as they are (no `text()`) fails it, on a row, not only the header.
#[tokio::test]
async fn formula_cells_are_neutralised_and_round_trip() {
    let people = [
        ("-ana", "annotator"),
        ("ben", "annotator"),
        ("-judy", "adjudicator"),
    ];
    let episodes = || -> Vec<crate::export::EpisodeSpec<'static>> {
        vec![
            ("=1+2", Some("@home"), vec![vec![1.0, 0.5, 0.25]]),
            ("-x", Some("+kitchen"), vec![vec![1.0, 0.4]]),
        ]
    };
    let src = build_store(&episodes(), &people).await;
    let dst = build_store(&episodes(), &people).await;
    for fx in [&src, &dst] {
        fx.t.store
            .raw_execute(
                "UPDATE frontiers SET letter = '+B' WHERE id = ?",
                (fx.fid("=1+2", 0, "B"),),
            )
            .await
            .unwrap();
    }
    let mut fids = src.frontiers.clone();
    fids.insert(("=1+2".into(), 0, "+B".into()), src.fid("=1+2", 0, "B"));
    for (ep, letter, ana, ben) in [
        ("=1+2", "A", "not_bad", "not_bad"),
        ("=1+2", "+B", "bad", "bad"),
        ("=1+2", "C", "bad", "not_bad"),
        // The argmax with s = 1 labelled bad: left out of the pool, listed in excluded.csv.
        ("-x", "A", "bad", "bad"),
        ("-x", "B", "bad", "bad"),
    ] {
        let fid = fids[&(ep.to_string(), 0, letter.to_string())];
        for (who, l) in [("-ana", ana), ("ben", ben)] {
            src.t.store.raw_execute("INSERT INTO labels (frontier_id, annotator_id, label, updated_at_ms) VALUES (?, ?, ?, 0)", (fid, src.people[who], l))
                .await
                .unwrap();
        }
    }

    // Labels CSV: text cells quoted, numbers as they are.
    let (csv, rows) = src.t.store.labels_csv().await.unwrap();
    assert_eq!(rows, 10);
    assert_no_formula("labels CSV", &csv);
    let text = String::from_utf8(csv.clone()).unwrap();
    assert!(text.contains("\n'=1+2,0,'+B,'-ana,bad\n"), "{text}");
    assert!(text.contains("\n'-x,0,B,ben,bad\n"), "{text}");
    // ... and read back unchanged: the same labels, the same export.
    let s = dst.t.store.import_labels(&csv).await.unwrap();
    assert_eq!((s.rows, s.inserted), (10, 10));
    let stored: String = dst
        .t
        .store
        .raw_scalar(
            "SELECT e.episode_id || '/' || f.letter || '/' || a.name FROM labels l \
             JOIN frontiers f ON f.id = l.frontier_id JOIN steps s ON s.id = f.step_id \
             JOIN episodes e ON e.id = s.episode_id JOIN annotators a ON a.id = l.annotator_id \
             WHERE f.letter = '+B' AND a.name = '-ana'",
            (),
        )
        .await
        .unwrap();
    assert_eq!(stored, "=1+2/+B/-ana");
    assert_eq!(dst.t.store.labels_csv().await.unwrap().0, csv);

    // The export's pool.csv and excluded.csv.
    let steps = src.t.store.load_dataset().await.unwrap();
    let export = ptp_calib::export::build(
        &steps,
        ptp_calib::calib::policy::Policy::Either,
        false,
        "2026-01-01T00:00:00Z",
        "t",
    )
    .unwrap();
    for (name, bytes) in &export.files {
        if name.ends_with(".csv") {
            assert_no_formula(name, bytes);
        }
    }
    let pool = &export
        .files
        .iter()
        .find(|(n, _)| n == "pool.csv")
        .unwrap()
        .1;
    let pool = cells(pool);
    // excluded.csv holds a row whose text cells would run as formulas: quoted, its number not.
    let excluded = &export
        .files
        .iter()
        .find(|(n, _)| n == "excluded.csv")
        .unwrap()
        .1;
    let excluded = cells(excluded);
    assert_eq!(excluded.len(), 2, "a header and one row: {excluded:?}");
    assert_eq!(
        excluded[1][..5],
        ["'-x", "0", "A", "1", "'+kitchen"].map(String::from),
        "{excluded:?}"
    );
    assert!(
        pool.contains(&vec![
            "'=1+2".into(),
            "0".into(),
            "'+B".into(),
            "0.5".into(),
            "'@home".into()
        ]),
        "{pool:?}"
    );

    // The adjudications CSV: a note typed as a formula, names and letters.
    let judy = src.people["-judy"];
    src.t
        .store
        .decide(
            judy,
            src.fid("=1+2", 0, "C"),
            ptp_calib::calib::policy::Label::Bad,
            Some("=HYPERLINK(\"http://x\")"),
        )
        .await
        .unwrap();
    let (adj, n) = src.t.store.adjudications_csv().await.unwrap();
    assert_eq!(n, 1);
    assert_no_formula("adjudications CSV", &adj);
    let row = &cells(&adj)[1];
    assert_eq!(row[0], "'=1+2");
    assert_eq!(row[4], "'-judy");
    assert_eq!(row[5], "'=HYPERLINK(\"http://x\")");
    assert_eq!(row[7], "'-ana=bad;ben=not_bad");
}
