//! Module camera (being written; see docs/architecture.md).
