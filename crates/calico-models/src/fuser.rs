//! Module fuser (being written; see docs/architecture.md).
