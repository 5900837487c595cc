//! The CPU's vector features, which decide onnxruntime's kernels: named in the start-up log
//! and in a self-check's failure.

/// The x86 vector features that decide which onnxruntime kernels run, for the log.
pub fn cpu_features() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        let features = [
            ("avx2", std::arch::is_x86_feature_detected!("avx2")),
            ("fma", std::arch::is_x86_feature_detected!("fma")),
            ("avx512f", std::arch::is_x86_feature_detected!("avx512f")),
            (
                "avx512vnni",
                std::arch::is_x86_feature_detected!("avx512vnni"),
            ),
            ("avxvnni", std::arch::is_x86_feature_detected!("avxvnni")),
        ];
        let present: Vec<&str> = features.iter().filter(|f| f.1).map(|f| f.0).collect();
        if present.is_empty() {
            "x86-64 baseline".into()
        } else {
            present.join(" ")
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        std::env::consts::ARCH.into()
    }
}
