//! ONNX models and their cards.
//!
//! A model is `<dir>/<name>.onnx` with its card `<dir>/<name>.json` beside it. The card, not
//! this code, says how inputs are centred, so a retrained model with another convention needs
//! no code change. The whole card is kept verbatim for `/info`.
//!
//! onnxruntime is loaded from a shared library at run time; it allows one environment per
//! process, so the environment lives in a process-wide slot and later servers in the same
//! process (tests) reuse it.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use ndarray::ArrayView3;
use ort::environment::Environment;
use ort::session::Session;
use ort::session::builder::{GraphOptimizationLevel, SessionBuilder};
use ort::value::TensorRef;
use serde::Deserialize;
use sha2::{Digest, Sha256};

use super::error::{Error, LoadError, Result};
use super::pair::Centering;
use crate::core::scan::VOXEL_RANGE;
use crate::core::solver::INLIER_THRESHOLD_RANGE;
use crate::core::verdict::Verifier;

/// Name of the graph input and outputs fixed by the ONNX contract (docs/design.md#contracts).
const INPUT: &str = "correspondences";
const OUTPUT_TRANSLATION: &str = "translation";
const OUTPUT_LOGITS: &str = "logits";

/// The fields of a model card the service acts on, plus the card itself.
#[derive(Debug, Clone)]
pub struct ModelCard {
    pub name: String,
    pub version: String,
    pub centering: Centering,
    pub opset: Option<u64>,
    /// The inlier label distance the model was trained with, in metres.
    pub inlier_threshold: Option<f32>,
    /// How far to trust an answer (`core::verdict`); a card without one answers `unverified`.
    pub verifier: Option<Arc<Verifier>>,
    /// How far to trust an answer over two scans' correspondences (`core::clouds`), fitted on
    /// the scans route's own evidence; `verifier` where the card has none.
    pub scans_verifier: Option<Arc<Verifier>>,
    /// The voxel the model's training scans were preprocessed at, in metres: the scans' grid
    /// when a clouds request sets none.
    pub voxel_size: Option<f64>,
    /// The card as written, passed through to `/info`.
    pub raw: serde_json::Value,
}

#[derive(Deserialize)]
struct CardFields {
    name: String,
    version: String,
    input_centering: Centering,
    opset: Option<u64>,
    inlier_threshold_m: Option<f32>,
    verifier: Option<Verifier>,
    scans_verifier: Option<Verifier>,
    /// Required: a card must say which graph it describes (`check_graph_hash`).
    onnx_sha256: String,
    /// Required: the pair whose answer the model must give before it is served (`SelfCheck`).
    golden: String,
    /// The voxel the model's training scans were preprocessed at, if the card says.
    voxel_size_m: Option<f64>,
}

impl ModelCard {
    pub fn from_json(raw: serde_json::Value) -> std::result::Result<Self, serde_json::Error> {
        let fields = CardFields::deserialize(&raw)?;
        if let Some(t) = fields.inlier_threshold_m
            && !INLIER_THRESHOLD_RANGE.contains(&t)
        {
            return Err(serde::de::Error::custom(format!(
                "inlier_threshold_m is {t}, outside {INLIER_THRESHOLD_RANGE:?} m"
            )));
        }
        for (section, verifier) in [
            ("verifier", &fields.verifier),
            ("scans_verifier", &fields.scans_verifier),
        ] {
            if let Some(verifier) = verifier {
                verifier
                    .check()
                    .map_err(|e| serde::de::Error::custom(format!("{section}.{e}")))?;
            }
        }
        // `/register` answers over correspondences alone: there is no free space to read.
        if fields
            .verifier
            .as_ref()
            .is_some_and(Verifier::reads_free_space)
        {
            return Err(serde::de::Error::custom(
                "verifier.features name log_free_space, which only scans_verifier can read",
            ));
        }
        if let Some(v) = fields.voxel_size_m
            && !VOXEL_RANGE.contains(&v)
        {
            return Err(serde::de::Error::custom(format!(
                "voxel_size_m is {v}, outside the scans' voxel range {VOXEL_RANGE:?} m"
            )));
        }
        if fields.onnx_sha256.is_empty() {
            return Err(serde::de::Error::custom("onnx_sha256 is empty"));
        }
        if fields.golden.is_empty() {
            return Err(serde::de::Error::custom("golden is empty"));
        }
        Ok(ModelCard {
            name: fields.name,
            version: fields.version,
            centering: fields.input_centering,
            opset: fields.opset,
            inlier_threshold: fields.inlier_threshold_m,
            verifier: fields.verifier.map(Arc::new),
            scans_verifier: fields.scans_verifier.map(Arc::new),
            voxel_size: fields.voxel_size_m,
            raw,
        })
    }
}

/// A model found on disk: its graph file, its card, and the golden pair its card names.
#[derive(Debug, Clone)]
pub struct ModelFile {
    pub onnx: PathBuf,
    pub card: Arc<ModelCard>,
    pub self_check: Arc<SelfCheck>,
}

/// The answer a model must give on its card's golden pair (`"golden"`, which every card must
/// name: a path relative to the model directory, `golden/<model>.json` for the exports, so a
/// model directory carries all that serving reads; written by `training/export.py`): the service's
/// default answer and the logits, within the file's tolerances. A quantised variant names its fp32 source's file and states its own,
/// looser logit tolerance (`quantization.logit_tolerance`).
#[derive(Debug, Clone, Deserialize)]
pub struct SelfCheck {
    #[serde(deserialize_with = "rows")]
    pub correspondences: Vec<f32>,
    pub logits: Vec<f32>,
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
    pub inliers: Vec<u32>,
    pub tolerance: f64,
    pub logit_tolerance: f64,
}

fn rows<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Vec<f32>, D::Error> {
    let rows = Vec::<[f32; 6]>::deserialize(d)?;
    Ok(rows.into_iter().flatten().collect())
}

impl SelfCheck {
    fn load(model_dir: &Path, card: &ModelCard) -> Result<Self, LoadError> {
        // `ModelCard::from_json` has required the field.
        let relative = card.raw["golden"].as_str().unwrap_or_default();
        let path = model_dir.join(relative);
        let fail = |message: String| LoadError::Model {
            path: path.clone(),
            message: format!("the golden pair of model {:?}: {message}", card.name),
        };
        let text = std::fs::read_to_string(&path).map_err(|e| fail(e.to_string()))?;
        let mut check: SelfCheck = serde_json::from_str(&text).map_err(|e| fail(e.to_string()))?;
        if check.logits.len() * 6 != check.correspondences.len() {
            return Err(fail("logits and correspondences differ in number".into()));
        }
        if let Some(looser) = card.raw["quantization"]["logit_tolerance"].as_f64() {
            check.logit_tolerance = looser;
        }
        Ok(check)
    }
}

/// A card's `onnx_sha256` (which `ModelCard::from_json` requires) must describe the very graph
/// beside it: a model file replaced or truncated without its card is refused rather than served
/// under the card's name.
fn check_graph_hash(onnx: &Path, card: &ModelCard) -> std::result::Result<(), String> {
    let Some(expected) = card.raw.get("onnx_sha256").and_then(|v| v.as_str()) else {
        return Err("its card has no onnx_sha256".into());
    };
    let bytes = std::fs::read(onnx).map_err(|e| format!("{}: {e}", onnx.display()))?;
    let found: String = Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    if found.eq_ignore_ascii_case(expected) {
        Ok(())
    } else {
        Err(format!(
            "its onnx_sha256 is {expected} but {} hashes to {found}: the card does not describe this graph",
            onnx.display()
        ))
    }
}

/// Finds every `<name>.onnx` in `dir` that has a `<name>.json` card, sorted by name. A model
/// whose card or golden pair cannot be read, or whose card is out of range or does not describe
/// its graph, is left out with the reason in the log, unless it is `default_model` (by its file
/// name), which fails discovery: a broken variant must not keep the others from being served.
pub fn discover(dir: &Path, default_model: &str) -> Result<Vec<ModelFile>, LoadError> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| load_err(dir, e.to_string()))? {
        let onnx = entry.map_err(|e| load_err(dir, e.to_string()))?.path();
        if onnx.extension().and_then(|e| e.to_str()) != Some("onnx") {
            continue;
        }
        match load_one(dir, &onnx) {
            Ok(Some(file)) => found.push(file),
            Ok(None) => tracing::warn!(model = %onnx.display(), "skipping model without a card"),
            Err(e) if onnx.file_stem().and_then(|s| s.to_str()) == Some(default_model) => {
                return Err(e);
            }
            Err(e) => tracing::error!(error = %e, "model left out"),
        }
    }
    found.sort_by(|a, b| a.card.name.cmp(&b.card.name));
    if let Some(twins) = found.windows(2).find(|w| w[0].card.name == w[1].card.name) {
        return Err(load_err(
            &twins[1].onnx,
            format!(
                "its card names it {:?}, as {} is already named",
                twins[1].card.name,
                twins[0].onnx.display()
            ),
        ));
    }
    if found.is_empty() {
        return Err(load_err(
            dir,
            "no <name>.onnx with a <name>.json card".into(),
        ));
    }
    Ok(found)
}

fn load_err(path: &Path, message: String) -> LoadError {
    LoadError::Model {
        path: path.to_owned(),
        message,
    }
}

/// The model of `onnx` with its card and golden pair; None if it has no card.
fn load_one(dir: &Path, onnx: &Path) -> Result<Option<ModelFile>, LoadError> {
    let card_path = onnx.with_extension("json");
    if !card_path.is_file() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(&card_path).map_err(|e| load_err(&card_path, e.to_string()))?;
    let raw = serde_json::from_str(&text).map_err(|e| load_err(&card_path, e.to_string()))?;
    let card = ModelCard::from_json(raw).map_err(|e| load_err(&card_path, e.to_string()))?;
    check_graph_hash(onnx, &card).map_err(|message| load_err(&card_path, message))?;
    let self_check = Arc::new(SelfCheck::load(dir, &card)?);
    Ok(Some(ModelFile {
        onnx: onnx.to_owned(),
        card: Arc::new(card),
        self_check,
    }))
}

static ENVIRONMENT: Mutex<Option<Environment>> = Mutex::new(None);

/// Loads the onnxruntime shared library and creates the process's environment, once; later
/// calls return the same environment whatever `library` they name.
pub fn init_runtime(library: &Path) -> Result<Environment, LoadError> {
    let mut slot = ENVIRONMENT.lock().unwrap_or_else(|p| p.into_inner());
    if slot.is_none() {
        let builder = ort::init_from(library)
            .map_err(|e| LoadError::Runtime(format!("{}: {e}", library.display())))?;
        let env = builder
            .with_name("detarnet")
            .build()
            .map_err(|e| LoadError::Runtime(e.to_string()))?;
        *slot = Some(env);
    }
    Ok(slot.clone().expect("set above"))
}

/// Thread settings of one session; set explicitly so that the sessions of a worker pool share
/// the machine's cores rather than each assuming all of them.
#[derive(Debug, Clone, Copy)]
pub struct SessionThreads {
    pub intra_op: usize,
    /// Intra-op threads busy-wait between operators (see `ServeArgs::intra_op_spinning`).
    pub spinning: bool,
}

/// Raw graph outputs for a batch of `batch` pairs of `n` correspondences.
#[derive(Debug, Clone)]
pub struct NetworkOutput {
    /// `[batch][3]`, flattened.
    pub translation: Vec<f32>,
    /// `[batch][n]`, flattened.
    pub logits: Vec<f32>,
}

/// One onnxruntime session of one model. Not shared: `run` needs `&mut`, so each inference
/// thread owns its sessions and no lock sits on the request path.
pub struct Network {
    session: Session,
    card: Arc<ModelCard>,
    threads: SessionThreads,
}

impl Network {
    pub fn load(
        environment: &Environment,
        file: &ModelFile,
        threads: SessionThreads,
    ) -> Result<Self, LoadError> {
        let err = |message: String| LoadError::Model {
            path: file.onnx.clone(),
            message,
        };
        let step = |e: ort::Error<SessionBuilder>| err(e.to_string());
        let session = Session::builder(environment)
            .map_err(|e| err(e.to_string()))?
            .with_intra_threads(threads.intra_op)
            .map_err(step)?
            .with_inter_threads(1)
            .map_err(step)?
            .with_intra_op_spinning(threads.spinning)
            .map_err(step)?
            // Spin only while a run lasts: between runs the consensus has the cores.
            .with_config_entry("session.force_spinning_stop", "1")
            .map_err(step)?
            .with_inter_op_spinning(false)
            .map_err(step)?
            .with_optimization_level(GraphOptimizationLevel::All)
            .map_err(step)?
            .commit_from_file(&file.onnx)
            .map_err(|e| err(e.to_string()))?;
        let has_input = session.inputs().iter().any(|o| o.name() == INPUT);
        let has_outputs = [OUTPUT_TRANSLATION, OUTPUT_LOGITS]
            .iter()
            .all(|name| session.outputs().iter().any(|o| o.name() == *name));
        if !has_input || !has_outputs {
            return Err(err(format!(
                "graph must take `{INPUT}` and give `{OUTPUT_TRANSLATION}` and `{OUTPUT_LOGITS}`"
            )));
        }
        Ok(Network {
            session,
            card: file.card.clone(),
            threads,
        })
    }

    pub fn card(&self) -> &Arc<ModelCard> {
        &self.card
    }

    pub fn threads(&self) -> SessionThreads {
        self.threads
    }

    /// Runs the graph on `input`, `[batch][n][6]` flattened, already centred.
    pub fn run(&mut self, input: &[f32], batch: usize, n: usize) -> Result<NetworkOutput> {
        let fail = |e: String| Error::Inference(e);
        let view = ArrayView3::from_shape((batch, n, 6), input).map_err(|e| fail(e.to_string()))?;
        let tensor = TensorRef::from_array_view(view).map_err(|e| fail(e.to_string()))?;
        let outputs = self
            .session
            .run(ort::inputs![INPUT => tensor])
            .map_err(|e| fail(e.to_string()))?;
        let extract = |name: &str, len: usize| -> Result<Vec<f32>> {
            let (_, data) = outputs[name]
                .try_extract_tensor::<f32>()
                .map_err(|e| fail(e.to_string()))?;
            if data.len() != len {
                return Err(fail(format!(
                    "output `{name}` has {} values, expected {len}",
                    data.len()
                )));
            }
            Ok(data.to_vec())
        };
        Ok(NetworkOutput {
            translation: extract(OUTPUT_TRANSLATION, batch * 3)?,
            logits: extract(OUTPUT_LOGITS, batch * n)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn card_keeps_unknown_fields_and_reads_centering() {
        let raw = serde_json::json!({
            "name": "m", "version": "1", "input_centering": "mean_of_both_clouds",
            "opset": 17, "inlier_threshold_m": 0.1, "validation": {"recall": 0.9},
            "onnx_sha256": "00", "golden": "g.json", "voxel_size_m": 0.05
        });
        let card = ModelCard::from_json(raw.clone()).unwrap();
        assert_eq!(card.centering, Centering::MeanOfBothClouds);
        assert_eq!(card.opset, Some(17));
        assert_eq!(card.inlier_threshold, Some(0.1));
        assert_eq!(card.raw, raw);
    }

    #[test]
    fn card_with_a_threshold_out_of_range_is_rejected() {
        for t in [0.0, -0.1, 1e-9, 1e30] {
            let raw = serde_json::json!({
                "name": "m", "version": "1", "input_centering": "none", "inlier_threshold_m": t,
                "onnx_sha256": "00", "golden": "g.json"
            });
            let err = ModelCard::from_json(raw).unwrap_err().to_string();
            assert!(err.contains("inlier_threshold_m"), "{t}: {err}");
        }
    }

    /// A card of `name` for a graph of no bytes, naming a golden pair written by the export.
    fn card_of_an_empty_graph(name: &str) -> String {
        serde_json::json!({
            "name": name, "version": "1", "input_centering": "none",
            "onnx_sha256": EMPTY_SHA256,
            "golden": concat!(env!("CARGO_MANIFEST_DIR"), "/model/golden/detarnet-indoor-small.json"),
        })
        .to_string()
    }

    #[test]
    fn two_cards_with_one_name_fail_discovery() {
        let dir = std::env::temp_dir().join(format!("detarnet-twins-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for file in ["a", "b"] {
            std::fs::write(dir.join(format!("{file}.onnx")), b"").unwrap();
            std::fs::write(
                dir.join(format!("{file}.json")),
                card_of_an_empty_graph("same"),
            )
            .unwrap();
        }
        let err = discover(&dir, "a").unwrap_err().to_string();
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(err.contains("\"same\"") && err.contains("a.onnx"), "{err}");
    }

    #[test]
    fn card_without_centering_is_rejected() {
        let raw = serde_json::json!({
            "name": "m", "version": "1", "onnx_sha256": "00", "golden": "g.json"
        });
        assert!(ModelCard::from_json(raw).is_err());
    }

    /// The SHA-256 of no bytes.
    const EMPTY_SHA256: &str = "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855";

    #[test]
    fn a_card_without_a_graph_hash_or_golden_pair_or_with_a_voxel_out_of_range_is_rejected() {
        let card = |extra: serde_json::Value| {
            let mut raw =
                serde_json::json!({"name": "m", "version": "1", "input_centering": "none"});
            raw.as_object_mut()
                .unwrap()
                .extend(extra.as_object().unwrap().clone());
            ModelCard::from_json(raw).map_err(|e| e.to_string())
        };
        let no_hash = card(serde_json::json!({"golden": "g.json"})).unwrap_err();
        assert!(no_hash.contains("onnx_sha256"), "{no_hash}");
        for golden in [serde_json::json!({}), serde_json::json!({"golden": ""})] {
            let mut fields = serde_json::json!({"onnx_sha256": "00"});
            fields
                .as_object_mut()
                .unwrap()
                .extend(golden.as_object().unwrap().clone());
            let err = card(fields).unwrap_err();
            assert!(err.contains("golden"), "{golden}: {err}");
        }
        let named = serde_json::json!({"onnx_sha256": "00", "golden": "g.json"});
        for voxel in [0.0, -0.05, 1e9] {
            let mut fields = named.clone();
            fields["voxel_size_m"] = voxel.into();
            let err = card(fields).unwrap_err();
            assert!(err.contains("voxel_size_m"), "{voxel}: {err}");
        }
        let mut fields = named;
        fields["voxel_size_m"] = 0.05.into();
        assert!(card(fields).is_ok());
    }

    #[test]
    fn a_broken_variant_is_left_out_and_a_broken_default_fails_discovery() {
        let dir = std::env::temp_dir().join(format!("detarnet-broken-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut unchecked: serde_json::Value =
            serde_json::from_str(&card_of_an_empty_graph("unchecked")).unwrap();
        unchecked.as_object_mut().unwrap().remove("golden");
        let mut lost: serde_json::Value =
            serde_json::from_str(&card_of_an_empty_graph("lost")).unwrap();
        lost["golden"] = "no/such/golden.json".into();
        let cards = [
            ("good", card_of_an_empty_graph("good")),
            ("broken", "{not a card".to_owned()),
            ("unchecked", unchecked.to_string()),
            ("lost", lost.to_string()),
        ];
        for (file, card) in &cards {
            std::fs::write(dir.join(format!("{file}.onnx")), b"").unwrap();
            std::fs::write(dir.join(format!("{file}.json")), card).unwrap();
        }
        let found = discover(&dir, "good").map(|f| f.len());
        let errors: Vec<String> = ["broken", "unchecked", "lost"]
            .iter()
            .map(|default| discover(&dir, default).unwrap_err().to_string())
            .collect();
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(found.unwrap(), 1);
        assert!(errors[0].contains("broken.json"), "{}", errors[0]);
        assert!(errors[1].contains("golden"), "{}", errors[1]);
        assert!(
            errors[2].contains("the golden pair of model \"lost\""),
            "{}",
            errors[2]
        );
    }
}
