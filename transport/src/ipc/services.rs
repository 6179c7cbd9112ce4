//! The iceoryx2 services of a run, opened the same way by both sides, and the waits on them.

use std::time::Duration;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use super::domain::{port_error, reason, TransportOpenError};
use super::tunables::{
    BACKPRESSURE_SLEEP, CONTROL_BUFFER, REPORT_BUFFER, SPARE_PORTS, TRANSITION_BUFFER,
};
use crate::codec::{WireBatchHeader, WireControl, WirePolicyHeader, WireReportHeader};

/// Marks the wire headers of [`crate::codec`] as data iceoryx2's shared memory may hold, under
/// a type name that every process of the run checks when it opens a service.
macro_rules! zero_copy_send {
    ($($ty:ty => $name:literal),* $(,)?) => {$(
        // SAFETY: the header is `repr(C)` and holds plain numbers only, without padding: no
        // pointer or reference, so its bytes mean the same in every process of this build,
        // which is what the type name identifies.
        unsafe impl ZeroCopySend for $ty {
            unsafe fn type_name() -> &'static str {
                $name
            }
        }
    )*};
}

zero_copy_send!(
    WireBatchHeader => "sqt::WireBatchHeader",
    WireReportHeader => "sqt::WireReportHeader",
    WirePolicyHeader => "sqt::WirePolicyHeader",
    WireControl => "sqt::WireControl",
);

pub(super) fn service_name(name: &str) -> Result<ServiceName, TransportOpenError> {
    ServiceName::new(name).map_err(|e| TransportOpenError::Name {
        what: "service name",
        name: name.to_owned(),
        reason: reason(e),
    })
}

fn service_error(service: &str, e: impl std::fmt::Debug) -> TransportOpenError {
    TransportOpenError::Service {
        service: service.to_owned(),
        reason: reason(e),
    }
}

/// The service limits both sides request (the first creator's values win; openers must ask for
/// no more, so both derive them from the same `num_actors`).
#[derive(Clone, Copy, Debug)]
pub(super) struct Limits {
    ports: usize,
}

impl Limits {
    pub(super) fn new(num_actors: usize) -> Self {
        Limits {
            ports: num_actors + SPARE_PORTS,
        }
    }
    fn nodes(self) -> usize {
        self.ports + 2
    }
}

pub(super) type Pub<H, T = f32> = Publisher<ipc::Service, [T], H>;
pub(super) type Sub<H, T = f32> = Subscriber<ipc::Service, [T], H>;

pub(super) fn transitions_service(
    node: &Node<ipc::Service>,
    limits: Limits,
) -> Result<PubSubFactory<ipc::Service, [f32], WireBatchHeader>, TransportOpenError> {
    node.service_builder(&service_name("transitions")?)
        .publish_subscribe::<[f32]>()
        .user_header::<WireBatchHeader>()
        .max_publishers(limits.ports)
        .max_subscribers(1)
        .max_nodes(limits.nodes())
        .subscriber_max_buffer_size(TRANSITION_BUFFER)
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(|e| service_error("transitions", e))
}

pub(super) fn reports_service(
    node: &Node<ipc::Service>,
    limits: Limits,
) -> Result<PubSubFactory<ipc::Service, [u8], WireReportHeader>, TransportOpenError> {
    node.service_builder(&service_name("reports")?)
        .publish_subscribe::<[u8]>()
        .user_header::<WireReportHeader>()
        .max_publishers(limits.ports)
        .max_subscribers(1)
        .max_nodes(limits.nodes())
        .subscriber_max_buffer_size(REPORT_BUFFER)
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(|e| service_error("reports", e))
}

pub(super) fn policy_service(
    node: &Node<ipc::Service>,
    limits: Limits,
) -> Result<PubSubFactory<ipc::Service, [f32], WirePolicyHeader>, TransportOpenError> {
    node.service_builder(&service_name("policy")?)
        .publish_subscribe::<[f32]>()
        .user_header::<WirePolicyHeader>()
        .history_size(1)
        .subscriber_max_buffer_size(1)
        .subscriber_max_borrowed_samples(1)
        .enable_safe_overflow(true)
        .max_publishers(1)
        .max_subscribers(limits.ports)
        .max_nodes(limits.nodes())
        .open_or_create()
        .map_err(|e| service_error("policy", e))
}

pub(super) fn control_service(
    node: &Node<ipc::Service>,
    limits: Limits,
    actor_id: u32,
) -> Result<PubSubFactory<ipc::Service, [WireControl], ()>, TransportOpenError> {
    node.service_builder(&service_name(&format!("control/{actor_id}"))?)
        .publish_subscribe::<[WireControl]>()
        .max_publishers(1)
        .max_subscribers(4)
        .max_nodes(limits.nodes())
        .subscriber_max_buffer_size(CONTROL_BUFFER)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| service_error(&format!("control/{actor_id}"), e))
}

pub(super) fn event_service(
    node: &Node<ipc::Service>,
    limits: Limits,
    name: &str,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, TransportOpenError> {
    node.service_builder(&service_name(name)?)
        .event()
        .max_notifiers(limits.ports)
        .max_listeners(limits.ports)
        .max_nodes(limits.nodes())
        .open_or_create()
        .map_err(|e| service_error(name, e))
}

pub(super) fn notifier(
    node: &Node<ipc::Service>,
    limits: Limits,
    name: &str,
) -> Result<Notifier<ipc::Service>, TransportOpenError> {
    event_service(node, limits, name)?
        .notifier_builder()
        .create()
        .map_err(|e| port_error(format!("a notifier on `{name}`"), e))
}

pub(super) fn listener(
    node: &Node<ipc::Service>,
    limits: Limits,
    name: &str,
) -> Result<Listener<ipc::Service>, TransportOpenError> {
    event_service(node, limits, name)?
        .listener_builder()
        .create()
        .map_err(|e| port_error(format!("a listener on `{name}`"), e))
}

/// Sleeps on `listener` until it is notified or `timeout` passes; drains its notifications.
pub(super) fn sleep_on(listener: &Listener<ipc::Service>, timeout: Duration) {
    if listener.timed_wait(|_| {}, timeout).is_err() {
        // A broken listener must not turn the wait into a spin.
        std::thread::sleep(timeout.min(Duration::from_millis(10)));
    }
}

/// How a publisher waits while the learner's buffer is full: it sleeps between tries.
/// iceoryx2's own wait yields 10,000 times before it sleeps, so blocked actors would keep
/// both cores of a small machine busy and slow the learner that is to free the room.
pub(super) fn wait_for_room(info: &BackpressureInfo, timeout: Duration) -> BackpressureAction {
    if info.elapsed_time > timeout {
        return BackpressureAction::DiscardDataAndFail;
    }
    if info.retries > 0 {
        std::thread::sleep(BACKPRESSURE_SLEEP);
    }
    BackpressureAction::Retry
}
