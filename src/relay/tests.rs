//! Unit tests of the relay with mock ports.

use super::*;
