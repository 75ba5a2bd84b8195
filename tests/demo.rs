//! The README's first command, `x0 demo`, runs end to end and is re-runnable.

mod common;

use common::*;

#[test]
fn demo_runs_and_reruns() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    for _ in 0..2 {
        let o = run(&["demo", "--out", out.to_str().unwrap()]);
        assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
        let s = stdout(&o);
        assert!(
            s.contains("3/4") && s.contains("VALID") && s.contains("4/4 x0 eval"),
            "{s}"
        );
    }
    assert!(out.join("x0gt_synth-test.csv").is_file());
    assert!(
        out.join("scores/x0gt_synth-test/scores_bop19.json")
            .is_file()
    );
    assert!(out.join("synth/test/000001/scene_gt.json").is_file());
}
