//! Start-up checks of each model, before the listeners bind: its answer on its card's golden
//! pair (`self_checked`, which the offline commands share) and one warm-up run per session.

use ort::environment::Environment;

use super::cpu::cpu_features;
use super::guard::guarded;
use crate::core::model::{ModelFile, Network, SessionThreads};
use crate::core::pair::Correspondences;
use crate::core::{PairRequest, disagreement, register_batch};
use crate::error::StartError;

/// The models that load and whose answer on their card's golden pair agrees with the card on
/// this CPU. A model that fails either is not served: it is left out, with an error in the log
/// naming it (and for a disagreement, the CPU's features and how); if it is the default model,
/// start-up fails.
pub fn self_checked(
    environment: &Environment,
    files: Vec<ModelFile>,
    default_model: &str,
    threads: SessionThreads,
) -> Result<Vec<ModelFile>, StartError> {
    let mut served = Vec::with_capacity(files.len());
    for file in files {
        let name = file.card.name.clone();
        match self_check(environment, &file, threads) {
            Ok(()) => served.push(file),
            Err(e) if name == default_model => return Err(e),
            Err(e) => tracing::error!(model = %name, error = %e, "model left out"),
        }
    }
    Ok(served)
}

/// Loads one model and checks its answer on its card's golden pair.
fn self_check(
    environment: &Environment,
    file: &ModelFile,
    threads: SessionThreads,
) -> Result<(), StartError> {
    let mut network = Network::load(environment, file, threads)?;
    let name = &file.card.name;
    let checked = guarded(name, || disagreement(&mut network, &file.self_check));
    match checked.map_err(|e| StartError::Config(format!("self-check of model {name:?}: {e}")))? {
        None => Ok(()),
        Some(how) => {
            let cpu = cpu_features();
            tracing::error!(model = %name, cpu, disagreement = %how, "model fails its self-check on this CPU; not served");
            Err(StartError::Config(format!(
                "model {name:?} fails its self-check on this CPU ({cpu}): {how}"
            )))
        }
    }
}

/// Warm-up input size: big enough to touch every kernel, small enough to start fast.
const WARMUP_N: usize = 256;

/// One run of a network and the solver on a fixed input, so that the first request does not
/// pay for session initialisation, and a model or card that cannot answer fails start-up.
pub(super) fn warm_up(network: &mut Network) -> Result<(), StartError> {
    let values: Vec<f32> = (0..WARMUP_N * 6)
        .map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0)
        .collect();
    let request = PairRequest {
        pair: Correspondences::new(values).expect("warm-up input is finite"),
        options: Default::default(),
    };
    let name = network.card().name.clone();
    guarded(&name, || register_batch(network, &[&request]))
        .map(|_| ())
        .map_err(|e| {
            StartError::Config(format!(
                "model {:?} failed its warm-up run: {e}",
                network.card().name
            ))
        })
}
