//! Process-boundary tests.
