//! Red lights as NAVSIM v2's scorer sees them (`PDMObservation._get_traffic_light_geometries` and the metric
//! cache's `_interpolate_traffic_light_status`): per 2 Hz keyframe, the polygons of the on-route lane
//! connectors whose light is red; 10 Hz step k holds keyframe k / 5 (zero-order hold).

use crate::pdm::geometry::{Aabb, P2, aabb};
use crate::scene::context::{MapLayer, MapPolygon, TrafficLightStatus};

/// Steps per keyframe (0.5 s at 10 Hz).
const STEPS_PER_KEYFRAME: usize = 5;

/// One red lane connector's polygon.
#[derive(Debug, Clone)]
pub struct RedRing {
    /// The lane connector id.
    pub id: String,
    /// Its polygon (open ring).
    pub ring: Vec<P2>,
    /// Bounding box of the ring.
    pub aabb: Aabb,
}

/// The red on-route connectors per keyframe.
#[derive(Debug, Clone, Default)]
pub struct RedLights {
    keyframes: Vec<Vec<RedRing>>,
}

impl RedLights {
    /// Keeps the red statuses whose id is on the route; the polygon is the map's LANE / LANE_CONNECTOR
    /// polygon of that id (validation makes sure there is one).
    pub fn new(statuses: &[Vec<TrafficLightStatus>], polygons: &[MapPolygon], route_lane_ids: &[String]) -> Self {
        let keyframes = statuses
            .iter()
            .map(|frame| {
                frame
                    .iter()
                    .filter(|s| s.is_red && route_lane_ids.contains(&s.lane_connector_id))
                    .filter_map(|s| {
                        let p = polygons.iter().find(|p| {
                            p.token == s.lane_connector_id
                                && matches!(p.layer, MapLayer::Lane | MapLayer::LaneConnector)
                        })?;
                        Some(RedRing {
                            id: s.lane_connector_id.clone(),
                            ring: p.exterior.clone(),
                            aabb: aabb(&p.exterior),
                        })
                    })
                    .collect()
            })
            .collect();
        Self { keyframes }
    }

    /// The red polygons at 10 Hz step `k` (none past the last keyframe given).
    pub fn at_step(&self, k: usize) -> &[RedRing] {
        self.keyframes.get(k / STEPS_PER_KEYFRAME).map(Vec::as_slice).unwrap_or(&[])
    }
}
