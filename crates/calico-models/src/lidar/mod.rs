//! Module lidar (being written; see docs/architecture.md).
