//! `isph study`: a small study runs every variant, scores it against the closed form, writes
//! the table and the chart, and `--rescore` rebuilds the same table from the runs; the
//! stability classes follow the summary's figures.

mod common;
use isph::prelude::*;
use isph::study::{classify, rescore_study, run_study};

#[test]
fn a_study_scores_every_variant_and_rescoring_reproduces_the_table() {
    let dir = common::temp_dir("study");
    let study = dir.join("tiny.ron");
    let case = common::case_path("taylor_green_2d.ron");
    std::fs::write(
        &study,
        format!(
            r#"Study(
    name: "tiny",
    case: "{}",
    metric: TaylorGreen,
    until_s: Some(0.05),
    series: [(label: "ISPH", set: []), (label: "WCSPH", set: ["scheme=Wcsph()"])],
    points: [(label: "25^2", set: ["spacing_m=0.04"]), (label: "50^2", set: ["spacing_m=0.02"])],
)"#,
            case.display()
        ),
    )
    .expect("study file");
    let out = dir.join("out");
    let rows = run_study(&study, &out, Some(1)).expect("study runs");
    assert_eq!(rows.len(), 4);
    for r in &rows {
        assert_eq!(r.status, "completed", "{} {}", r.series, r.point);
        // The score is the run's own closed-form error, from its summary.json.
        let run = out.join(format!(
            "runs/{}_{}/summary.json",
            (r.series == "WCSPH") as usize,
            (r.point == "50^2") as usize
        ));
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(run).expect("summary")).expect("json");
        let expected = summary["scalars"]["taylor_green_l2_error"]
            .as_f64()
            .expect("error");
        assert_eq!(r.error, expected);
        assert!(r.error > 0.0 && r.error < 0.05, "{}", r.error);
        assert!(r.wall_s > 0.0);
    }
    assert_eq!(rows[0].fluid_particles, 625);
    assert_eq!(rows[1].fluid_particles, 2500);
    // The observed order between the two points of a series.
    let order = (rows[0].error / rows[1].error).ln() / 2f64.ln();
    assert!((rows[1].observed_order - order).abs() < 1e-12);
    let csv = std::fs::read_to_string(out.join("study.csv")).expect("csv");
    assert_eq!(csv.lines().count(), 5);
    let svg = std::fs::read_to_string(out.join("study.svg")).expect("svg");
    assert!(svg.contains("ISPH") && svg.contains("WCSPH") && svg.contains("<svg"));
    // Rescoring runs nothing and gives the same table.
    let again = rescore_study(&study, &out).expect("rescore");
    assert_eq!(
        std::fs::read_to_string(out.join("study.csv")).expect("csv"),
        csv
    );
    assert_eq!(again.len(), 4);
}

#[test]
fn stability_classes_follow_the_summary() {
    let case = common::load_case("hydrostatic_2d.ron", &[]);
    let wave = (9.81f64 * 0.4).sqrt();
    let summary = |status: &str, guard: u64, speed: f64, pair: f64| {
        serde_json::json!({
            "status": status, "wall_guard_events": guard,
            "final_max_speed_m_s": speed, "min_pair_distance_over_spacing": pair,
        })
    };
    let still = 0.001 * wave;
    assert_eq!(
        classify(&summary("completed", 0, still, 0.8), &case, true),
        "stable"
    );
    assert_eq!(
        classify(&summary("completed", 0, 0.02 * wave, 0.8), &case, true),
        "energy growing in still water"
    );
    // A moving scene is not judged by the still-water rule.
    assert_eq!(
        classify(&summary("completed", 0, 0.02 * wave, 0.8), &case, false),
        "stable"
    );
    assert_eq!(
        classify(&summary("completed", 3, still, 0.8), &case, true),
        "particles through a wall"
    );
    assert_eq!(
        classify(&summary("completed", 0, still, 0.05), &case, true),
        "particle clumping"
    );
    let failed = |what: &str| summary(&format!("failed at step 9 in {what}"), 0, still, 0.8);
    assert_eq!(
        classify(&failed("stability: unstable: fluid speed"), &case, true),
        "speed blow-up"
    );
    assert_eq!(
        classify(
            &failed("pressure_solve: pressure solve did not converge"),
            &case,
            true
        ),
        "pressure solve not converging"
    );
    assert_eq!(
        classify(&failed("corrector: non-finite velocity"), &case, true),
        "non-finite values"
    );
}

/// Every shipped study (assets/studies/*.ron) parses, and every one of its series at every
/// point is a valid case: a typo in a study's override would otherwise surface only when
/// the study reaches that run, possibly hours in.
#[test]
fn every_shipped_study_resolves_to_valid_cases() {
    let dir = common::repo_root().join("assets/studies");
    let mut files: Vec<_> = std::fs::read_dir(&dir)
        .expect("assets/studies")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == "ron"))
        .collect();
    files.sort();
    assert!(files.len() >= 6, "shipped studies: {files:?}");
    let mut runs = 0;
    for file in &files {
        let study = isph::study::Study::load(file).unwrap_or_else(|e| panic!("{e:#}"));
        let case_path = file.parent().expect("folder").join(&study.case);
        if let Some(peers) = &study.peers {
            let peers = file.parent().expect("folder").join(peers);
            assert!(
                peers.exists(),
                "{}: peers file {}",
                file.display(),
                peers.display()
            );
        }
        for series in &study.series {
            for point in &study.points {
                let mut overrides = series.set.clone();
                overrides.extend(point.set.iter().cloned());
                Case::load_with_overrides(&case_path, &overrides).unwrap_or_else(|e| {
                    panic!(
                        "{}: series {:?} at {:?}: {e}",
                        file.display(),
                        series.label,
                        point.label
                    )
                });
                runs += 1;
            }
        }
    }
    println!(
        "{} studies, {runs} runs, every one a valid case",
        files.len()
    );
}
