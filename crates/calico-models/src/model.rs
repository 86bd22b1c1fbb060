//! Module model (being written; see docs/architecture.md).
