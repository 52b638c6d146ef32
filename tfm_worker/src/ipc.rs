//! The iceoryx2 services a worker and its clients share: their names and the one place their
//! limits are set (a client opens a service with the same settings the worker created it with).
//!
//! Worker `ID` of group `GROUP` serves request-response `hexgait/GROUP/tfm/ID` (payload `[u8]`
//! both ways, the bytes of [`crate::wire`]) and listens on event `hexgait/GROUP/tfm/ID/wake`,
//! which a client notifies after every request so an idle worker sleeps instead of polling.

use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, request_response};

/// `b.open_or_create()` (with `create`) or `b.open()`, its error saying which service.
macro_rules! open_or_create {
    ($b:expr, $create:expr, $name:expr) => {
        if $create {
            $b.open_or_create()
                .map_err(|e| ipc_err(format!("creating service {}", $name))(&e))
        } else {
            $b.open()
                .map_err(|e| ipc_err(format!("opening service {}", $name))(&e))
        }
    };
}

/// Request-response service of one worker.
pub type RrService = request_response::PortFactory<ipc::Service, [u8], (), [u8], ()>;
/// Wake-up event service of one worker.
pub type WakeService = event::PortFactory<ipc::Service>;

/// Clients (actors, benches) one worker can serve at once.
pub const MAX_CLIENTS: usize = 128;
/// Requests one client may have in flight at one worker.
pub const MAX_ACTIVE_REQUESTS_PER_CLIENT: usize = 4;
/// Initial size of a request or reply buffer [bytes]; larger ones are allocated as needed.
pub const INITIAL_SLICE_BYTES: usize = 64 * 1024;

/// The name of worker `id`'s request-response service.
pub fn service_name(group: &str, id: u32) -> String {
    format!("hexgait/{group}/tfm/{id}")
}

/// A failure of iceoryx2 itself, with what was being done.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("iceoryx2: {what}: {detail}")]
pub struct IpcError {
    /// What was being done.
    pub what: String,
    /// iceoryx2's error.
    pub detail: String,
}

pub(crate) fn ipc_err(what: impl Into<String>) -> impl FnOnce(&dyn std::fmt::Debug) -> IpcError {
    let what = what.into();
    move |e| IpcError {
        what,
        detail: format!("{e:?}"),
    }
}

/// Checks a group name: it becomes part of service names.
pub fn check_group(group: &str) -> Result<(), String> {
    let ok = !group.is_empty()
        && group.len() <= 64
        && group
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
    if ok {
        Ok(())
    } else {
        Err(format!(
            "TFM worker group {group:?}: use 1 to 64 letters, digits, '-' or '_'"
        ))
    }
}

/// iceoryx2's configuration with its folder at `root` (`None`: iceoryx2's own, `/tmp/iceoryx2/`
/// with the prefix `iox2_`, unless an `iceoryx2.toml` says otherwise). With a root, the files
/// under `/dev/shm` get a prefix made from the root too, so processes that name different roots
/// share nothing, as if on different machines; a worker and its actors must name the same one.
pub fn config(root: Option<&std::path::Path>) -> Result<Config, IpcError> {
    let mut c = Config::global_config().clone();
    let Some(root) = root else {
        return Ok(c);
    };
    let bad = |why: String| IpcError {
        what: format!("the iceoryx2 root {}", root.display()),
        detail: why,
    };
    std::fs::create_dir_all(root).map_err(|e| bad(e.to_string()))?;
    let abs = std::fs::canonicalize(root).map_err(|e| bad(e.to_string()))?;
    let mut text = abs
        .to_str()
        .ok_or_else(|| bad("not UTF-8".into()))?
        .to_string();
    if !text.ends_with('/') {
        text.push('/');
    }
    let path = Path::new(text.as_bytes()).map_err(|e| bad(format!("{e:?}")))?;
    c.global.set_root_path(&path);
    let hash = crate::wire::fingerprint(text.as_bytes());
    let prefix = format!("hx{:012x}_", hash & 0xffff_ffff_ffff);
    c.global.prefix = FileName::new(prefix.as_bytes()).map_err(|e| bad(format!("{e:?}")))?;
    Ok(c)
}

/// A node named `name`, in the iceoryx2 folder `root` ([`config`]). With `handle_signals`,
/// iceoryx2 catches SIGINT and SIGTERM and the program asks [`Node::wait`] whether to stop;
/// without, signals are left to the program.
pub fn node(
    name: &str,
    handle_signals: bool,
    root: Option<&std::path::Path>,
) -> Result<Node<ipc::Service>, IpcError> {
    let config = config(root)?;
    let name: NodeName = name
        .try_into()
        .map_err(|e| ipc_err(format!("node name {name:?}"))(&e))?;
    NodeBuilder::new()
        .name(&name)
        .config(&config)
        .signal_handling_mode(if handle_signals {
            SignalHandlingMode::HandleTerminationRequests
        } else {
            SignalHandlingMode::Disabled
        })
        .create::<ipc::Service>()
        .map_err(|e| ipc_err("creating a node")(&e))
}

fn service(name: &str) -> Result<ServiceName, IpcError> {
    name.try_into()
        .map_err(|e| ipc_err(format!("service name {name:?}"))(&e))
}

/// Opens (`create`: or creates) worker `id`'s request-response service.
pub fn request_response(
    node: &Node<ipc::Service>,
    group: &str,
    id: u32,
    create: bool,
) -> Result<RrService, IpcError> {
    let name = service_name(group, id);
    let b = node
        .service_builder(&service(&name)?)
        .request_response::<[u8], [u8]>()
        .max_servers(1)
        .max_clients(MAX_CLIENTS)
        .max_nodes(MAX_CLIENTS + 2)
        .max_active_requests_per_client(MAX_ACTIVE_REQUESTS_PER_CLIENT)
        .max_response_buffer_size(2)
        .max_borrowed_responses_per_pending_response(2)
        .max_loaned_requests(2);
    open_or_create!(b, create, name)
}

/// The prefix of a client's own wake-up event service in `group` (the worker opens only names
/// under it).
pub fn client_wake_prefix(group: &str) -> String {
    format!("hexgait/{group}/tfm-client/")
}

/// Opens (`create`: or creates) a client's wake-up event service `name`: one listener (the
/// client), a notifier per worker.
pub fn client_wake(
    node: &Node<ipc::Service>,
    name: &str,
    create: bool,
) -> Result<WakeService, IpcError> {
    event(node, name, 1, MAX_WORKERS_NOTIFYING, create)
}

fn event(
    node: &Node<ipc::Service>,
    name: &str,
    listeners: usize,
    notifiers: usize,
    create: bool,
) -> Result<WakeService, IpcError> {
    let b = node
        .service_builder(&service(name)?)
        .event()
        .max_listeners(listeners)
        .max_notifiers(notifiers)
        .max_nodes(notifiers + listeners);
    open_or_create!(b, create, name)
}

/// Workers that may notify one client.
pub const MAX_WORKERS_NOTIFYING: usize = 64;

/// Opens (`create`: or creates) worker `id`'s wake-up event service.
pub fn wake(
    node: &Node<ipc::Service>,
    group: &str,
    id: u32,
    create: bool,
) -> Result<WakeService, IpcError> {
    let name = format!("{}/wake", service_name(group, id));
    event(node, &name, 2, MAX_CLIENTS, create)
}
