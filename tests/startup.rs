//! Operator faults on the real binary: each is refused at start-up with one line on stderr and
//! a non-zero exit status, never a backtrace or a server that starts half-working.

mod common;

use std::path::Path;
use std::process::{Command, Output};

/// `detarnet serve` on ephemeral ports (unless `extra` names `--http`) with `model_dir`.
fn serve(model_dir: &Path, extra: &[&str]) -> Output {
    let http = if extra.contains(&"--http") {
        &[][..]
    } else {
        &["--http", "127.0.0.1:0"][..]
    };
    Command::new(env!("CARGO_BIN_EXE_detarnet"))
        .arg("serve")
        .args(http)
        .args(["--grpc", "127.0.0.1:0"])
        .arg("--model-dir")
        .arg(model_dir)
        .args(["--default-model", "detarnet-indoor-small"])
        .args(extra)
        // A backtrace must not appear even where the environment asks for one.
        .env("RUST_BACKTRACE", "1")
        .output()
        .expect("binary runs")
}

/// Exits non-zero with a one-line message on stderr that contains `expected`.
fn assert_refused(output: &Output, expected: &str) {
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "started: {stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    let message = lines.iter().find(|l| l.contains(expected));
    assert!(message.is_some(), "no line with {expected:?} in {stderr}");
    assert!(
        !stderr.contains("backtrace") && !stderr.contains("panicked"),
        "{stderr}"
    );
}

#[test]
fn a_card_out_of_range_is_refused() {
    for threshold in [0.0, -0.1, 1e30] {
        let dir = common::model_dir_with("threshold", |card| {
            card["inlier_threshold_m"] = threshold.into();
        });
        assert_refused(&serve(&dir, &[]), "inlier_threshold_m");
        std::fs::remove_dir_all(dir).unwrap();
    }
    // The voxel the model was trained at must be one a scan may be preprocessed at.
    for voxel in [0.0, -0.05, 1e9] {
        let dir = common::model_dir_with("voxel", |card| card["voxel_size_m"] = voxel.into());
        assert_refused(&serve(&dir, &[]), "voxel_size_m");
        std::fs::remove_dir_all(dir).unwrap();
    }
}

#[test]
fn a_card_whose_scans_verifier_this_build_cannot_read_is_refused() {
    let dir = common::model_dir_with("scans-verifier-features", |card| {
        let mut scans = card["verifier"].clone();
        scans["features"][0] = "log_something_else".into();
        card["scans_verifier"] = scans;
    });
    assert_refused(&serve(&dir, &[]), "scans_verifier.features");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn a_card_whose_pair_verifier_reads_the_free_space_of_scans_is_refused() {
    // `/register` has correspondences alone: no sensor, so no free space to read.
    let dir = common::model_dir_with("pair-verifier-free-space", |card| {
        let pair = &mut card["verifier"];
        pair["features"]
            .as_array_mut()
            .unwrap()
            .push("log_free_space".into());
        for (field, value) in [
            ("mean", 0.0),
            ("scale", 1.0),
            ("weights", 0.0),
            ("right_mean", 0.0),
        ] {
            pair[field].as_array_mut().unwrap().push(value.into());
        }
    });
    assert_refused(&serve(&dir, &[]), "only scans_verifier can read");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn a_card_that_names_no_graph_hash_or_no_golden_pair_is_refused() {
    for field in ["onnx_sha256", "golden"] {
        let dir = common::model_dir_with(&format!("no-{field}"), |card| {
            card.as_object_mut().unwrap().remove(field);
        });
        assert_refused(&serve(&dir, &[]), field);
        std::fs::remove_dir_all(dir).unwrap();
    }
}

#[test]
fn every_shipped_card_names_its_graph_hash_and_golden_pair() {
    let dir = common::repo_path("model");
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("json") {
            continue;
        }
        let card: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        for field in ["onnx_sha256", "golden"] {
            assert!(card[field].is_string(), "{}: no {field}", path.display());
        }
    }
}

#[test]
fn a_card_with_an_unknown_centring_is_refused() {
    let dir = common::model_dir_with("centring", |card| {
        card["input_centering"] = "median".into();
    });
    assert_refused(&serve(&dir, &[]), "cannot load model");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn a_corrupt_model_file_is_refused() {
    let dir = common::model_dir_with("corrupt", |_| {});
    std::fs::write(dir.join("detarnet-indoor-small.onnx"), b"not an onnx graph").unwrap();
    assert_refused(&serve(&dir, &[]), "detarnet-indoor-small");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn a_graph_that_its_card_does_not_describe_is_refused() {
    // Another model's graph under this card's name: its hash is not the card's.
    let dir = common::model_dir_with("swapped", |_| {});
    std::fs::copy(
        common::repo_path("model/detarnet-adjacent.onnx"),
        dir.join("detarnet-indoor-small.onnx"),
    )
    .unwrap();
    assert_refused(&serve(&dir, &[]), "does not describe this graph");
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn a_missing_model_is_refused() {
    // No model at all, and no default model among those present.
    let empty = std::env::temp_dir().join(format!("detarnet-empty-{}", std::process::id()));
    std::fs::create_dir_all(&empty).unwrap();
    assert_refused(
        &serve(&empty, &[]),
        "no <name>.onnx with a <name>.json card",
    );
    std::fs::remove_dir_all(empty).unwrap();
    let dir = common::model_dir_with("other-default", |card| card["name"] = "other".into());
    let output = serve(&dir, &[]);
    assert_refused(
        &output,
        "default model \"detarnet-indoor-small\" is not among",
    );
    std::fs::remove_dir_all(dir).unwrap();
    let missing = std::env::temp_dir().join("detarnet-no-such-model-dir");
    assert_refused(&serve(&missing, &[]), "does not exist");
    let file = common::repo_path("model/detarnet-indoor-small.json");
    assert_refused(&serve(&file, &[]), "is not a directory");
}

#[test]
fn flags_out_of_range_are_refused() {
    let dir = common::repo_path("model");
    for flag in ["--workers", "--max-in-flight", "--max-pairs", "--max-batch"] {
        assert_refused(&serve(&dir, &[flag, "0"]), flag);
    }
    // The sampled 2560 correspondences come first whatever the cap.
    assert_refused(
        &serve(&dir, &["--max-candidates", "2559"]),
        "--max-candidates",
    );
}

#[test]
fn a_body_limit_above_the_body_budget_is_refused() {
    let dir = common::repo_path("model");
    let budget = ["--body-budget-bytes", "1000000"];
    for (over, within) in [
        ("--max-body-bytes", "--max-cloud-body-bytes"),
        ("--max-cloud-body-bytes", "--max-body-bytes"),
    ] {
        let extra = [&budget[..], &[over, "2000000", within, "1000000"]].concat();
        assert_refused(&serve(&dir, &extra), over);
    }
}

#[test]
fn a_port_already_taken_is_refused() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let address = taken.local_addr().unwrap().to_string();
    let output = serve(&common::repo_path("model"), &["--http", &address]);
    assert_refused(&output, "in use");
}

#[test]
fn a_missing_onnxruntime_library_is_refused() {
    let output = serve(
        &common::repo_path("model"),
        &["--onnxruntime-lib", "/nonexistent/libonnxruntime.so"],
    );
    assert_refused(&output, "onnxruntime library");
}

#[test]
fn a_default_model_that_fails_its_self_check_is_refused() {
    // The card names another model's golden pair: the answers cannot agree.
    let dir = common::model_dir_with("self-check", |card| {
        let other = common::repo_path("model/golden/detarnet-indoor.json");
        card["golden"] = other.to_str().unwrap().into();
    });
    let output = serve(&dir, &[]);
    assert_refused(&output, "fails its self-check on this CPU");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("logits differ"), "{stderr}");
    std::fs::remove_dir_all(dir).unwrap();
}

#[tokio::test]
async fn a_variant_that_fails_its_self_check_is_left_out() {
    let dir = common::model_dir_with("left-out", |_| {});
    let name = "detarnet-indoor-small";
    std::fs::copy(dir.join(format!("{name}.onnx")), dir.join("wrong.onnx")).unwrap();
    let text = std::fs::read_to_string(dir.join(format!("{name}.json"))).unwrap();
    let mut card: serde_json::Value = serde_json::from_str(&text).unwrap();
    card["name"] = "wrong".into();
    let other = common::repo_path("model/golden/detarnet-indoor.json");
    card["golden"] = other.to_str().unwrap().into();
    std::fs::write(dir.join("wrong.json"), card.to_string()).unwrap();
    let server = common::start(&["--model-dir", dir.to_str().unwrap()]).await;
    let info: serde_json::Value =
        common::get_json(format!("{}/info", common::base_url(&server))).await;
    assert_eq!(common::model_names(&info), [name]);
    server.shutdown().await.unwrap();
    std::fs::remove_dir_all(dir).unwrap();
}

/// A variant whose card cannot be read, is out of range or names no graph hash or golden pair is
/// left out (its reason in the log), and the server starts with the models that load.
#[tokio::test]
async fn a_variant_with_a_bad_card_is_left_out() {
    let dir = common::model_dir_with("bad-variants", |_| {});
    let name = "detarnet-indoor-small";
    let text = std::fs::read_to_string(dir.join(format!("{name}.json"))).unwrap();
    let shipped: serde_json::Value = serde_json::from_str(&text).unwrap();
    type Edit = fn(&mut serde_json::Value);
    let edits: [(&str, Edit); 4] = [
        ("unreadable", |card| *card = "{not a card".into()),
        ("no-hash", |card| {
            card.as_object_mut().unwrap().remove("onnx_sha256");
        }),
        ("no-golden", |card| {
            card.as_object_mut().unwrap().remove("golden");
        }),
        ("zero-voxel", |card| card["voxel_size_m"] = 0.0.into()),
    ];
    for (variant, edit) in edits {
        std::fs::copy(
            dir.join(format!("{name}.onnx")),
            dir.join(format!("{variant}.onnx")),
        )
        .unwrap();
        let mut card = shipped.clone();
        card["name"] = variant.into();
        edit(&mut card);
        let text = match card.as_str() {
            Some(raw) => raw.to_owned(),
            None => card.to_string(),
        };
        std::fs::write(dir.join(format!("{variant}.json")), text).unwrap();
    }
    let server = common::start(&["--model-dir", dir.to_str().unwrap()]).await;
    let info: serde_json::Value =
        common::get_json(format!("{}/info", common::base_url(&server))).await;
    assert_eq!(common::model_names(&info), [name]);
    server.shutdown().await.unwrap();
    std::fs::remove_dir_all(dir).unwrap();
}
