//! Workspace-level tests for calico.
//!
//! This package holds no library code: its test targets check the whole tree (`tidy.rs`: every source file
//! documents itself, stays under the size limit, CI runs the README's test command, and every path, section
//! citation and reference environment a file names is inside the repository; `deps.rs`: the manifests follow `docs/architecture.md`'s dependency direction). The
//! `xtask` commands are run end to end through the binary by `xtask/tests/end_to_end.rs`.
