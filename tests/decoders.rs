//! The request decoders on arbitrary bytes (the contract is in `fuzz/targets.rs`): the committed
//! corpus replayed, then a fixed, seeded budget of mutations of it, so that every test run
//! fuzzes a little and any failure reproduces. Deeper runs use libFuzzer (`fuzz/README.md`).

#[path = "../fuzz/targets.rs"]
mod targets;

use std::path::PathBuf;

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Mutated inputs per decoder on each test run.
const CASES: usize = 100_000;
/// Tokens that probe the numeric ranges and the formats' edge cases.
const TOKENS: [&[u8]; 16] = [
    b"1e39",
    b"-1e39",
    b"1e308",
    b"1e-45",
    b"-0",
    b"100000",
    b"100000.01",
    b"0.0001",
    b"10.000001",
    b"null",
    b"[]",
    b"{}",
    b"\"\"",
    b"[[0,0,0,0,0,0]]",
    b"\xff\xff\xff\xff\x0f",
    b"\x00",
];
/// Mutants grow no larger than this, so that the budget stays a few seconds.
const MAX_LEN: usize = 1 << 16;

fn corpus(target: &str) -> Vec<Vec<u8>> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("fuzz/corpus")
        .join(target);
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|entry| entry.unwrap().path())
        .collect();
    files.sort();
    files.iter().map(|f| std::fs::read(f).unwrap()).collect()
}

fn mutate(rng: &mut StdRng, corpus: &[Vec<u8>]) -> Vec<u8> {
    let mut input = corpus[rng.random_range(0..corpus.len())].clone();
    for _ in 0..rng.random_range(1..=4) {
        let at = rng.random_range(0..=input.len());
        match rng.random_range(0..6) {
            0 if !input.is_empty() => {
                let i = at.min(input.len() - 1);
                input[i] ^= 1 << rng.random_range(0..8);
            }
            1 => {
                let end = rng.random_range(at..=input.len().min(at + 16));
                input.drain(at..end);
            }
            2 => {
                let token = TOKENS[rng.random_range(0..TOKENS.len())];
                input.splice(at..at, token.iter().copied());
            }
            3 => {
                let bytes: Vec<u8> = (0..rng.random_range(1..8)).map(|_| rng.random()).collect();
                input.splice(at..at, bytes);
            }
            4 => {
                let end = rng.random_range(at..=input.len().min(at + 64));
                let copy = input[at..end].to_vec();
                input.splice(at..at, copy);
            }
            _ => {
                let other = &corpus[rng.random_range(0..corpus.len())];
                let from = rng.random_range(0..=other.len());
                input.truncate(at);
                input.extend_from_slice(&other[from..]);
            }
        }
    }
    input.truncate(MAX_LEN);
    input
}

#[test]
fn every_corpus_input_is_decoded_or_refused_with_a_4xx() {
    let limits = targets::default_limits();
    for (name, target) in targets::TARGETS {
        let inputs = corpus(name);
        assert!(!inputs.is_empty(), "the corpus of {name} is empty");
        for input in &inputs {
            target(&limits, input);
        }
    }
}

#[test]
fn mutated_inputs_are_decoded_or_refused_with_a_4xx() {
    let limits = targets::default_limits();
    for (k, (name, target)) in targets::TARGETS.into_iter().enumerate() {
        let inputs = corpus(name);
        let mut rng = StdRng::seed_from_u64(k as u64);
        for _ in 0..CASES {
            target(&limits, &mutate(&mut rng, &inputs));
        }
    }
}

/// An unknown field of a clouds body is refused at its name, before its value is read: a
/// value that would take most of the body (and many times its size, parsed) is never parsed,
/// which the error's position shows, and a body cut off inside it is refused the same way.
#[test]
fn an_unknown_clouds_field_is_refused_before_its_value_is_read() {
    let limits = targets::default_limits();
    let head = r#"{"source": [[0, 0, 0]], "target": [[0, 0, 1]], "junk": "#;
    let value = format!("[{}]", vec!["[1.5, 2.5, 3.5]"; 100_000].join(","));
    for body in [format!("{head}{value}}}"), format!("{head}{value}")] {
        let err = detarnet::api::decode_clouds_json(body.as_bytes(), &limits).unwrap_err();
        let message = err.to_string();
        assert!(message.contains("unknown field `junk`"), "{message}");
        let column: usize = message.rsplit("column ").next().unwrap().parse().unwrap();
        assert!(column <= head.len(), "{message}");
    }
    // The clouds are required as before.
    let err = detarnet::api::decode_clouds_json(br#"{"source": [[0, 0, 0]]}"#, &limits);
    let message = err.unwrap_err().to_string();
    assert!(message.contains("missing field `target`"), "{message}");
}
