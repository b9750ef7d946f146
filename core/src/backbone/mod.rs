//! KPConv-FPN backbone (facts §2–§3).

pub mod params;
