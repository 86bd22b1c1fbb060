//! Module nn (being written; see docs/architecture.md).
