//! `speal train` end to end on a one-pair synthetic dataset with the tiny preset: the run
//! folder's files, a resume that extends the run, and `speal eval` / `speal export` on what it
//! wrote. Needs the `train` feature (the default).
#![cfg(feature = "train")]

use std::path::Path;
use std::process::{Command, Output};

fn speal(args: &[&str], paths: &[&Path]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_speal"));
    c.args(args);
    for p in paths {
        c.arg(p);
    }
    c.output().unwrap()
}

fn ok(out: &Output) -> String {
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    text
}

#[test]
fn train_resume_eval_and_export() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let run = dir.path().join("run");
    ok(&speal(
        &[
            "synth",
            "--setting",
            "kitti",
            "--split",
            "train",
            "--pairs",
            "1",
            "--seed",
            "3",
            "-o",
        ],
        &[&data],
    ));
    let train = |steps: &str, resume: bool| {
        let mut args: Vec<&str> = vec![
            "train",
            "--preset",
            "speal-tiny",
            "--steps",
            steps,
            "--point-limit",
            "2500",
            "--quiet",
            "--seed",
            "9",
        ];
        if resume {
            args.extend(["--resume", "--rotation", "gravity", "--max-tilt-deg", "4"]);
        }
        let out = Command::new(env!("CARGO_BIN_EXE_speal"))
            .args(&args)
            .arg("--dataset")
            .arg(&data)
            .arg("--val")
            .arg(&data)
            .arg("--out")
            .arg(&run)
            .output()
            .unwrap();
        ok(&out)
    };
    let first = train("2", false);
    assert!(first.contains("neighbour limits calibrated"), "{first}");
    for f in [
        "config.json",
        "train.json",
        "log.jsonl",
        "checkpoint/weights.safetensors",
        "checkpoint/adam_m.safetensors",
        "checkpoint/state.json",
        "best.safetensors",
        "best.speal",
    ] {
        assert!(run.join(f).is_file(), "{f} missing");
    }
    let first_opts: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("train.json")).unwrap()).unwrap();
    assert_eq!(first_opts["augmentation"]["rotation"], "full");
    train("3", true);
    let log = std::fs::read_to_string(run.join("log.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let steps: Vec<u64> = lines
        .iter()
        .filter_map(|v| v["loss"].as_f64().and(v["step"].as_u64()))
        .collect();
    assert_eq!(steps, [1, 2, 3], "{log}");
    // The resume is recorded with the options it ran under (here: 3 steps instead of 2).
    let resumed: Vec<_> = lines.iter().filter(|v| v["resumed"] == true).collect();
    assert_eq!(resumed.len(), 1, "{log}");
    assert_eq!(resumed[0]["step"], 2);
    assert_eq!(resumed[0]["options"]["steps"], 3);
    let aug = |v: &serde_json::Value| v["augmentation"]["rotation"].clone();
    assert_eq!(aug(&resumed[0]["options"])["gravity"]["max_tilt_deg"], 4.0);
    let opts: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("train.json")).unwrap()).unwrap();
    assert_eq!(opts["steps"], 3);
    assert_eq!(aug(&opts)["gravity"]["max_tilt_deg"], 4.0);
    assert!(
        lines
            .iter()
            .any(|v| v["validation"] == true && v["rr"].is_number()),
        "{log}"
    );
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("checkpoint/state.json")).unwrap())
            .unwrap();
    assert_eq!(state["step"], 3);

    // The engine evaluates the best blob; the weights export back through the configuration.
    let report = dir.path().join("eval.json");
    ok(&speal(
        &["eval", "--model"],
        &[
            &run.join("best.speal"),
            Path::new("--dataset"),
            &data,
            Path::new("--json"),
            &report,
        ],
    ));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).unwrap()).unwrap();
    assert_eq!(v["summary"]["pairs"], 1);
    let blob = dir.path().join("exported.speal");
    ok(&speal(
        &["export", "--from"],
        &[
            &run.join("best.safetensors"),
            Path::new("--config"),
            &run.join("config.json"),
            Path::new("-o"),
            &blob,
        ],
    ));
    assert!(std::fs::metadata(&blob).unwrap().len() > 1000);

    // A new run warm-started from the trained weights starts from them (every tensor loaded).
    let warm = dir.path().join("warm");
    let init = |from: &Path| {
        speal(
            &[
                "train",
                "--steps",
                "1",
                "--quiet",
                "--no-calibrate",
                "--point-limit",
                "2500",
            ],
            &[
                Path::new("--config"),
                &run.join("config.json"),
                Path::new("--dataset"),
                &data,
                Path::new("--out"),
                &warm,
                Path::new("--init-from"),
                from,
            ],
        )
    };
    ok(&init(&run.join("best.safetensors")));
    let log = std::fs::read_to_string(warm.join("log.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
    let trained = speal_exporter::import::read_safetensors(&run.join("best.safetensors")).unwrap();
    assert_eq!(first["loaded"], trained.len(), "{log}");
    assert_eq!(first["fresh"], serde_json::json!([]), "{log}");
    // A file that holds no weights is refused with its name.
    let out = init(&run.join("config.json"));
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("config.json"), "{err}");
}
