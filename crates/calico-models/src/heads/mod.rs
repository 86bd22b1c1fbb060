//! Module heads (being written; see docs/architecture.md).
