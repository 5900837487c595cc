#![no_main]

// Each target runs one of the shared checks; the others are unused here.
#[allow(dead_code)]
#[path = "../targets.rs"]
mod targets;

use std::sync::LazyLock;

use detarnet::limits::Limits;

static LIMITS: LazyLock<Limits> = LazyLock::new(targets::default_limits);

libfuzzer_sys::fuzz_target!(|data: &[u8]| targets::protobuf_batch(&LIMITS, data));
