//! Module decoder (being written; see docs/architecture.md).
