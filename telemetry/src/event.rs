//! The subset of TensorFlow's `Event` and `Summary` protobuf messages that
//! scalar logging needs, declared by hand with `prost` derives.
//!
//! Field numbers follow `tensorflow/core/util/event.proto` and
//! `tensorflow/core/framework/summary.proto`. The `oneof` members used here are
//! declared as `optional` fields, which has the same wire encoding (a value is
//! written whenever it is set, even when it is zero); unknown fields in files
//! from other writers are skipped on decoding.

/// One record of an event file (`tensorflow.Event`).
#[derive(Clone, PartialEq, prost::Message)]
pub struct Event {
    /// Seconds since the Unix epoch when the event was written.
    #[prost(double, tag = "1")]
    pub wall_time: f64,
    /// Global training step of the event.
    #[prost(int64, tag = "2")]
    pub step: i64,
    /// Event file format version; set in the first record only
    /// (`"brain.Event:2"`, see [`crate::FILE_VERSION`]).
    #[prost(string, optional, tag = "3")]
    pub file_version: Option<String>,
    /// Summary values recorded at this step.
    #[prost(message, optional, tag = "5")]
    pub summary: Option<Summary>,
}

/// A set of summary values (`tensorflow.Summary`).
#[derive(Clone, PartialEq, prost::Message)]
pub struct Summary {
    /// The values.
    #[prost(message, repeated, tag = "1")]
    pub value: Vec<SummaryValue>,
}

/// One tagged value of a summary (`tensorflow.Summary.Value`); only scalars.
#[derive(Clone, PartialEq, prost::Message)]
pub struct SummaryValue {
    /// Name of the time series, e.g. `"loss/policy"`.
    #[prost(string, tag = "1")]
    pub tag: String,
    /// The scalar value (the `simple_value` member of the `value` oneof).
    #[prost(float, optional, tag = "2")]
    pub simple_value: Option<f32>,
}

impl Event {
    /// The scalars of this event as `(step, tag, value)`, in record order.
    pub fn scalars(&self) -> Vec<(i64, String, f32)> {
        self.summary
            .iter()
            .flat_map(|s| s.value.iter())
            .filter_map(|v| v.simple_value.map(|x| (self.step, v.tag.clone(), x)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    #[test]
    fn zero_scalar_is_still_encoded() {
        let v = SummaryValue {
            tag: "t".into(),
            simple_value: Some(0.0),
        };
        // tag: field 1 len 1 "t"; simple_value: field 2 fixed32 0.0.
        assert_eq!(v.encode_to_vec(), [0x0a, 1, b't', 0x15, 0, 0, 0, 0]);
    }

    #[test]
    fn event_wire_format() {
        let e = Event {
            wall_time: 1.0,
            step: 3,
            file_version: None,
            summary: Some(Summary {
                value: vec![SummaryValue {
                    tag: "a".into(),
                    simple_value: Some(1.0),
                }],
            }),
        };
        let mut expected = vec![0x09];
        expected.extend_from_slice(&1.0f64.to_le_bytes());
        expected.extend_from_slice(&[0x10, 3, 0x2a, 10, 0x0a, 8, 0x0a, 1, b'a', 0x15]);
        expected.extend_from_slice(&1.0f32.to_le_bytes());
        assert_eq!(e.encode_to_vec(), expected);
        assert_eq!(Event::decode(expected.as_slice()).unwrap(), e);
    }
}
