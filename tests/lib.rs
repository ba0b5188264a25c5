//! Shared helpers of the integration tests (the tests themselves are in `integration/`).
