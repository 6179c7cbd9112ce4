//! Where one run's iceoryx2 resources live, and this process's node in them.

use std::path::PathBuf;

use iceoryx2::prelude::*;
use sqt_common::fnv1a;

/// Where one run's iceoryx2 resources live: a prefix for the shared-memory files and a private
/// root directory for node and service files.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct IpcDomain {
    prefix: String,
}

impl IpcDomain {
    /// The domain of the run in `run_dir`: the prefix is derived from the directory's canonical
    /// path, so every process started on the same run directory (by `sqt train` or by hand)
    /// meets there, and runs in different directories never see each other.
    ///
    /// # Errors
    /// The directory cannot be resolved (it does not exist).
    pub fn for_run_dir(run_dir: &std::path::Path) -> std::io::Result<Self> {
        let path = run_dir.canonicalize()?;
        let hash = fnv1a(path.to_string_lossy().as_bytes());
        Ok(IpcDomain {
            prefix: format!("sqt{:012x}_", hash & 0xffff_ffff_ffff),
        })
    }

    /// The shared-memory file prefix.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// The root directory of node and service files.
    pub fn root_dir(&self) -> PathBuf {
        std::env::temp_dir()
            .join("sqt-iceoryx2")
            .join(self.prefix.trim_end_matches('_'))
    }

    pub(super) fn config(&self) -> Result<Config, TransportOpenError> {
        let mut config = Config::default();
        config.global.prefix = FileName::new(self.prefix.as_bytes())
            .map_err(|e| TransportOpenError::new("the prefix", e))?;
        let root = self.root_dir();
        std::fs::create_dir_all(&root).map_err(|e| TransportOpenError::new("the root dir", e))?;
        let mut root = root.to_string_lossy().into_owned();
        root.push('/');
        config.global.set_root_path(
            &Path::new(root.as_bytes()).map_err(|e| TransportOpenError::new("the root path", e))?,
        );
        Ok(config)
    }

    /// Removes every shared-memory file and node/service file of this domain. Only for a
    /// supervisor whose processes have all exited.
    pub fn remove_all(&self) {
        if let Ok(entries) = std::fs::read_dir("/dev/shm") {
            for entry in entries.flatten() {
                if entry
                    .file_name()
                    .to_string_lossy()
                    .starts_with(&self.prefix)
                {
                    let _ = std::fs::remove_file(entry.path());
                }
            }
        }
        let _ = std::fs::remove_dir_all(self.root_dir());
    }

    /// The shared-memory files of this domain that exist now.
    pub fn shm_files(&self) -> Vec<String> {
        std::fs::read_dir("/dev/shm")
            .map(|entries| {
                entries
                    .flatten()
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|n| n.starts_with(&self.prefix))
                    .collect()
            })
            .unwrap_or_default()
    }
}

/// The iceoryx2 transport could not be set up.
#[derive(Debug, thiserror::Error)]
#[error("cannot set up the shared-memory transport ({what}): {message}")]
pub struct TransportOpenError {
    /// The step that failed.
    pub what: String,
    /// iceoryx2's reason.
    pub message: String,
}

impl TransportOpenError {
    pub(super) fn new(what: impl Into<String>, e: impl std::fmt::Debug) -> Self {
        TransportOpenError {
            what: what.into(),
            message: format!("{e:?}"),
        }
    }
}

/// Creates this process's node, after removing what dead processes of the domain left behind.
pub(super) fn open_node(
    domain: &IpcDomain,
    name: &str,
) -> Result<Node<ipc::Service>, TransportOpenError> {
    let config = domain.config()?;
    let node = NodeBuilder::new()
        .name(&NodeName::new(name).map_err(|e| TransportOpenError::new("the node name", e))?)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .config(&config)
        .create::<ipc::Service>()
        .map_err(|e| TransportOpenError::new("the node", e))?;
    remove_dead_nodes(&config);
    Ok(node)
}

fn remove_dead_nodes(config: &Config) {
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            let _ = view.try_remove_stale_resources();
        }
        CallbackProgression::Continue
    });
}
