//! Top-down rendering of scenes (placeholder, filled in below).
