//! A test's output folder that is removed when the test passes; shared by the integration
//! tests (`tests/common`) and the examples' tests (`#[path]`), which need no more of
//! `common`.

use std::path::{Path, PathBuf};

/// A test's output folder under the system's temp folder, fresh, removed when the test
/// passes (its guard dropped without a panic) and kept where it failed, for a look at what
/// the run wrote. Kept either way, every CI run left 40 folders (130 MB) behind.
pub fn temp_dir(tag: &str) -> TempDir {
    let d = std::env::temp_dir().join(format!("isph-test-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    TempDir(d)
}

/// See [`temp_dir`]; derefs to the folder's path.
pub struct TempDir(PathBuf);

impl std::ops::Deref for TempDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for TempDir {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<std::ffi::OsStr> for TempDir {
    fn as_ref(&self) -> &std::ffi::OsStr {
        self.0.as_os_str()
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept for a look: {}", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}
