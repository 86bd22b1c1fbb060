//! Module config (being written; see docs/architecture.md).
