//! The synthetic racing world rtrl trains and is tested in by default.
//!
//! Tracks with black border walls, a deterministic car model, a driver's-view renderer drawn
//! like the game, the `rtrl-sim` window and its telemetry server speaking the same protocol as
//! the game's plugin (DESIGN.md §9). It links no libtorch and type-checks for Windows.
