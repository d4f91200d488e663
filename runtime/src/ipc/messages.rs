//! Wire types exchanged through shared memory.
//!
//! All are `#[repr(C)]` with an explicit iceoryx2 type name so that outside tools (the `iox2`
//! CLI, Python `iceoryx2==0.10.0` with `ctypes` structures) can open the services: iceoryx2
//! compares type name, size and alignment when a port is opened. Sizes and alignments are pinned
//! by compile-time assertions below; changing a layout is a protocol change.

use iceoryx2::prelude::ZeroCopySend;
use ptbc_numerics::MetricsRow;

/// Kind of a [`ClockSample`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ClockKind {
    /// An ordinary integration step.
    Step = 0,
    /// A jump (reset of the continuous state) at this step.
    Jump = 1,
    /// Last entry of the run; agents finish after it.
    Final = 2,
    /// The run is aborted; agents stop at once.
    Abort = 3,
}

impl TryFrom<u32> for ClockKind {
    type Error = u32;

    fn try_from(v: u32) -> Result<Self, u32> {
        match v {
            0 => Ok(Self::Step),
            1 => Ok(Self::Jump),
            2 => Ok(Self::Final),
            3 => Ok(Self::Abort),
            other => Err(other),
        }
    }
}

/// One entry of the coordinator's clock (service `clock`), the wire form of
/// [`ptbc_numerics::ClockEntry`] (see `bootstrap::to_wire`). Type name `ptbc::ClockEntry` (the
/// name outside readers match, kept from when this type had it), 80 bytes, alignment 8.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("ptbc::ClockEntry")]
pub struct ClockSample {
    pub step: u64,
    /// A [`ClockKind`] as `u32`.
    pub kind: u32,
    pub _reserved: u32,
    pub t: f64,
    pub h: f64,
    pub c: [f64; 3],
    pub g: [f64; 3],
}

impl ClockSample {
    /// The decoded kind; `Err(raw)` for a value this build does not know.
    pub fn kind(&self) -> Result<ClockKind, u32> {
        ClockKind::try_from(self.kind)
    }
}

/// User header carrying only a sequence number (`clock`, `metrics`, `control`).
/// Type name `ptbc::SeqHeader`, 8 bytes, alignment 8.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("ptbc::SeqHeader")]
pub struct SeqHeader {
    /// 0 for the first sample a publisher sends, +1 per sample.
    pub seq: u64,
}

/// User header of `agent/<i>/xhat` samples. Type name `ptbc::XhatHeader`, 24 bytes, alignment 8.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("ptbc::XhatHeader")]
pub struct XhatHeader {
    pub seq: u64,
    pub step: u64,
    pub stage: u32,
    pub agent: u32,
}

/// User header of `agent/<i>/telemetry` samples. Type name `ptbc::TelemetryHeader`, 24 bytes,
/// alignment 8.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("ptbc::TelemetryHeader")]
pub struct TelemetryHeader {
    pub seq: u64,
    pub step: u64,
    pub agent: u32,
    /// Application defined; 0 means "ok".
    pub status: u32,
}

/// One sample of the coordinator's live metrics (service `metrics`): the grid point's step and
/// its [`MetricsRow`] values in the order of `metrics.csv` (t, E_yhat, E_y, observer_error,
/// disturbance_error, control_max), made by [`MetricsSample::from_row`].
/// Type name `ptbc::MetricsSample`, 56 bytes, alignment 8 (`step u64` then six `f64`).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
#[type_name("ptbc::MetricsSample")]
pub struct MetricsSample {
    /// Grid index of the point.
    pub step: u64,
    /// [`MetricsRow::values`] of the point.
    pub values: [f64; MetricsRow::LEN],
}

impl MetricsSample {
    /// The sample of grid point `step`.
    pub fn from_row(step: u64, row: &MetricsRow) -> Self {
        Self {
            step,
            values: row.values(),
        }
    }
}

/// Request of the `config` handshake. Type name `ptbc::Hello`, 32 bytes, alignment 8.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("ptbc::Hello")]
pub struct Hello {
    pub run_id: u64,
    pub agent: u32,
    pub pid: u32,
    /// The iceoryx2 id of the agent's `control` publisher (`UniquePublisherId::value()`, a
    /// `u128`, as `[low 64 bits, high 64 bits]`): the coordinator accepts `Ready` and `Abort`
    /// of this agent only from that publisher. 0 when the caller has none.
    pub control_publisher: [u64; 2],
}

impl Hello {
    /// The hello of agent `agent` of run `run_id` from this process, whose `control` publisher
    /// is `control_publisher`.
    pub fn new(run_id: u64, agent: u32, control_publisher: u128) -> Self {
        Self {
            run_id,
            agent,
            pid: std::process::id(),
            control_publisher: split_u128(control_publisher),
        }
    }

    /// [`Hello::control_publisher`] as the `u128` iceoryx2 uses.
    pub fn control_publisher(&self) -> u128 {
        u128::from(self.control_publisher[0]) | (u128::from(self.control_publisher[1]) << 64)
    }
}

fn split_u128(v: u128) -> [u64; 2] {
    [v as u64, (v >> 64) as u64]
}

/// Response user header of the `config` handshake. Type name `ptbc::ConfigReplyHeader`,
/// 8 bytes, alignment 4. `status` 0 = accepted (payload: bincode of the config), otherwise a
/// [`crate::ipc::RejectReason`] code (payload: UTF-8 reason).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("ptbc::ConfigReplyHeader")]
pub struct ConfigReplyHeader {
    pub status: u32,
    pub _reserved: u32,
}

/// Kind of a [`ControlMsg`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum ControlKind {
    /// The sending agent has created all its ports and waits for step 0.
    Ready = 1,
    /// The sending agent gives up; `code` says why (application defined).
    Abort = 2,
    /// An outside tool asks the coordinator to stop the run (accepted from anyone, recorded as
    /// unverified).
    Stop = 3,
}

impl TryFrom<u32> for ControlKind {
    type Error = u32;

    fn try_from(v: u32) -> Result<Self, u32> {
        match v {
            1 => Ok(Self::Ready),
            2 => Ok(Self::Abort),
            3 => Ok(Self::Stop),
            other => Err(other),
        }
    }
}

/// Message on the `control` service (agents / tools -> coordinator).
/// Type name `ptbc::ControlMsg`, 24 bytes, alignment 8. `agent` and `pid` are claims: the
/// coordinator checks a `Ready` or `Abort` against the publisher the sample came from (see
/// [`Hello::control_publisher`]); a `Stop` is taken from anyone and recorded as unverified.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
#[type_name("ptbc::ControlMsg")]
pub struct ControlMsg {
    /// Step the sender was at (0 before the run started).
    pub step: u64,
    /// A [`ControlKind`] as `u32`.
    pub kind: u32,
    /// Sending agent, `u32::MAX` for an outside tool.
    pub agent: u32,
    pub pid: u32,
    pub code: u32,
}

impl ControlMsg {
    pub fn kind(&self) -> Result<ControlKind, u32> {
        ControlKind::try_from(self.kind)
    }
}

const _: () = {
    use std::mem::{align_of, size_of};
    assert!(size_of::<ClockSample>() == 80 && align_of::<ClockSample>() == 8);
    assert!(size_of::<SeqHeader>() == 8 && align_of::<SeqHeader>() == 8);
    assert!(size_of::<XhatHeader>() == 24 && align_of::<XhatHeader>() == 8);
    assert!(size_of::<TelemetryHeader>() == 24 && align_of::<TelemetryHeader>() == 8);
    assert!(size_of::<MetricsSample>() == 56 && align_of::<MetricsSample>() == 8);
    assert!(size_of::<Hello>() == 32 && align_of::<Hello>() == 8);
    assert!(size_of::<ConfigReplyHeader>() == 8 && align_of::<ConfigReplyHeader>() == 4);
    assert!(size_of::<ControlMsg>() == 24 && align_of::<ControlMsg>() == 8);
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_control_publisher_id_survives_the_wire() {
        for v in [
            0,
            1,
            u128::from(u64::MAX),
            u128::MAX,
            0x0123_4567_89ab_cdef_fedc_ba98_7654_3210,
        ] {
            assert_eq!(Hello::new(1, 2, v).control_publisher(), v);
        }
    }
}
