//! The RoVerFly evaluator: flies a policy (a checkpoint, a live run followed over Zenoh, or
//! an ONNX file such as the published reference policy) through the paper's evaluation
//! protocol and writes JSON, CSV, PNG plots and a Markdown report beside the paper's figures.
//!
//! - [`policy`]: where a policy comes from, and the environment it flies in.
//! - [`onnx`]: the ONNX reader and interpreter.
//! - [`export`]: ONNX export of a snapshot's deterministic policy.
//! - [`metrics`]: RMSE, settling time, steady-state error, natural period.
//! - [`protocol`]: the suites (tracking, impulses, hover, the (m_P, l) grid).
//! - [`recover`]: whether any controller could have saved each failed episode (a privileged
//!   search with the true simulator).
//! - [`report`]: the outputs (plots drawn with `roverfly_common::plot`).
//! - [`follow`]: evaluating a live run's versions as they are published.

pub mod export;
pub mod follow;
pub mod metrics;
pub mod onnx;
pub mod policy;
pub mod protocol;
pub mod recover;
pub mod report;
