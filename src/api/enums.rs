//! The wire ↔ domain enum mappings, one `From`/`TryFrom` pair per enum, written once. The wire's value 0
//! (`*_UNSPECIFIED`) has no domain value: `TryFrom` answers [`Unspecified`] and the caller decides whether
//! that is a missing field or a default. [`read`] turns a raw `i32` field into a domain value or a violation
//! naming the field.

use super::pb;
use crate::{
    pdm::epdms::NavsimVersion,
    scene::{
        Violations,
        context::{AgentType, MapLayer, SceneType},
        sensors::{CameraId, DrivingCommand, ImageEncoding},
    },
};

/// The wire value 0 (`*_UNSPECIFIED`), which no domain value stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Unspecified;

/// One enum pair: every domain variant and the wire variant it is sent as.
macro_rules! wire_enum {
    ($wire:ty, $domain:ty, { $($w:ident <=> $d:ident),+ $(,)? }) => {
        impl From<$domain> for $wire {
            fn from(d: $domain) -> Self {
                type D = $domain;
                match d {
                    $(D::$d => Self::$w,)+
                }
            }
        }

        impl TryFrom<$wire> for $domain {
            type Error = Unspecified;

            fn try_from(w: $wire) -> Result<Self, Unspecified> {
                type W = $wire;
                match w {
                    $(W::$w => Ok(Self::$d),)+
                    W::Unspecified => Err(Unspecified),
                }
            }
        }
    };
}

wire_enum!(pb::DrivingCommand, DrivingCommand, {
    Left <=> Left, Straight <=> Straight, Right <=> Right, Unknown <=> Unknown,
});
wire_enum!(pb::CameraId, CameraId, {
    CamF0 <=> F0, CamL0 <=> L0, CamR0 <=> R0, CamL1 <=> L1, CamR1 <=> R1, CamL2 <=> L2, CamR2 <=> R2, CamB0 <=> B0,
});
wire_enum!(pb::ImageEncoding, ImageEncoding, { Jpeg <=> Jpeg, Png <=> Png, RawRgb8 <=> RawRgb8 });
wire_enum!(pb::MapLayer, MapLayer, {
    Roadblock <=> Roadblock, RoadblockConnector <=> RoadblockConnector, Lane <=> Lane,
    LaneConnector <=> LaneConnector, Intersection <=> Intersection, CarparkArea <=> CarparkArea,
    Crosswalk <=> Crosswalk, Walkway <=> Walkway, StopLine <=> StopLine,
});
wire_enum!(pb::AgentType, AgentType, {
    Vehicle <=> Vehicle, Pedestrian <=> Pedestrian, Bicycle <=> Bicycle, TrafficCone <=> TrafficCone,
    Barrier <=> Barrier, CzoneSign <=> CzoneSign, GenericObject <=> GenericObject,
});
wire_enum!(pb::SceneType, SceneType, { Original <=> Original, Synthetic <=> Synthetic });
wire_enum!(pb::NavsimVersion, NavsimVersion, { V22 <=> V2_2, V212 <=> V2_1_2 });

/// What an unspecified (0) wire value means for a field.
pub enum IfUnspecified<'a, D> {
    /// The field is required; the text says what to send.
    Required(&'a str),
    /// The field defaults to this value.
    Default(D),
}

/// Reads a raw wire enum field into its domain value. A value the wire does not know, or an unspecified one
/// where the field is required, is a violation naming the field (`None`).
pub fn read<W, D>(raw: i32, path: &str, unspecified: IfUnspecified<'_, D>, v: &mut Violations) -> Option<D>
where
    W: TryFrom<i32>,
    D: TryFrom<W, Error = Unspecified>,
{
    let Ok(wire) = W::try_from(raw) else {
        v.push(path, format!("unknown value {raw}"));
        return None;
    };
    match (D::try_from(wire), unspecified) {
        (Ok(d), _) => Some(d),
        (Err(Unspecified), IfUnspecified::Default(d)) => Some(d),
        (Err(Unspecified), IfUnspecified::Required(what)) => {
            v.push(path, format!("required: {what}"));
            None
        }
    }
}

/// The raw value of a domain enum on the wire.
pub fn raw<W: From<D> + Into<i32>, D>(d: D) -> i32 {
    W::from(d).into()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every wire value but 0 maps to a domain value and back to itself, and 0 maps to none.
    fn round_trips<W, D>(n: i32)
    where
        W: TryFrom<i32> + From<D> + Into<i32> + Copy,
        D: TryFrom<W, Error = Unspecified>,
    {
        let Ok(zero) = W::try_from(0) else { panic!("0 is a wire value") };
        assert!(D::try_from(zero).is_err());
        for raw in 1..n {
            let Ok(w) = W::try_from(raw) else { panic!("{raw} is a wire value") };
            let Ok(d) = D::try_from(w) else { panic!("{raw} has a domain value") };
            assert_eq!(W::from(d).into(), raw);
        }
        assert!(W::try_from(n).is_err(), "{n} values in all");
    }

    #[test]
    fn every_enum_round_trips() {
        round_trips::<pb::DrivingCommand, DrivingCommand>(5);
        round_trips::<pb::CameraId, CameraId>(9);
        round_trips::<pb::ImageEncoding, ImageEncoding>(4);
        round_trips::<pb::MapLayer, MapLayer>(10);
        round_trips::<pb::AgentType, AgentType>(8);
        round_trips::<pb::SceneType, SceneType>(3);
        round_trips::<pb::NavsimVersion, NavsimVersion>(3);
    }

    #[test]
    fn read_names_the_field() {
        let mut v = Violations::default();
        let req = IfUnspecified::Required("LEFT, STRAIGHT or RIGHT");
        assert_eq!(read::<pb::DrivingCommand, DrivingCommand>(2, "c", req, &mut v), Some(DrivingCommand::Straight));
        assert!(read::<pb::DrivingCommand, DrivingCommand>(0, "c", IfUnspecified::Required("x"), &mut v).is_none());
        assert!(read::<pb::DrivingCommand, DrivingCommand>(99, "d", IfUnspecified::Required("x"), &mut v).is_none());
        let dflt = IfUnspecified::Default(SceneType::Original);
        assert_eq!(read::<pb::SceneType, SceneType>(0, "s", dflt, &mut v), Some(SceneType::Original));
        let got: Vec<_> = v.0.iter().map(|f| (f.field.as_str(), f.description.as_str())).collect();
        assert_eq!(got, [("c", "required: x"), ("d", "unknown value 99")]);
    }
}
