//! Errors of the data layer. Each names the file and where in it the problem lies.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum CaseError {
    #[error("{file}: cannot read: {message}")]
    Io { file: String, message: String },
    #[error("{file}:{line}:{column}: {message}")]
    Syntax {
        file: String,
        line: usize,
        column: usize,
        message: String,
    },
    #[error("{file}: key `{key}`: {message}")]
    Invalid {
        file: String,
        key: String,
        message: String,
    },
    #[error("{file}: --set {item}: {message}")]
    Override {
        file: String,
        item: String,
        message: String,
    },
}
