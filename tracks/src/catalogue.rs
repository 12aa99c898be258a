//! The track catalogue: a track by name — a built-in one, `generated-SEED` for the generator's
//! track of that seed, or a track file. Geometry (`track`) and generation (`generator`) know
//! nothing of names.

use std::path::Path;

use crate::generator::generate;
use crate::track::{Track, TrackError, TrackSpec};

/// The built-in tracks, by name.
pub const BUILT_IN: [(&str, &str); 4] = [
    ("classic", include_str!("../tracks/classic.toml")),
    ("oval", include_str!("../tracks/oval.toml")),
    ("technical", include_str!("../tracks/technical.toml")),
    ("long", include_str!("../tracks/long.toml")),
];

/// A built-in track's spec by name.
pub fn built_in(name: &str) -> Result<TrackSpec, TrackError> {
    let (_, text) = BUILT_IN
        .iter()
        .find(|(known, _)| *known == name)
        .ok_or_else(|| unknown(name))?;
    toml::from_str(text).map_err(|source| TrackError::Parse {
        path: format!("built-in {name}"),
        source,
    })
}

/// A built-in track's spec by name, `generated-SEED` for the generator's track of that seed,
/// or a track file when `name_or_path` ends in `.toml`.
pub fn find_spec(name_or_path: &str) -> Result<TrackSpec, TrackError> {
    if name_or_path.ends_with(".toml") {
        TrackSpec::load(Path::new(name_or_path))
    } else if let Some(seed) = name_or_path.strip_prefix("generated-") {
        seed.parse()
            .map(generate)
            .map_err(|_| unknown(name_or_path))
    } else {
        built_in(name_or_path)
    }
}

/// The track [`find_spec`] names, built.
pub fn find(name_or_path: &str) -> Result<Track, TrackError> {
    Track::build(&find_spec(name_or_path)?)
}

fn unknown(name: &str) -> TrackError {
    TrackError::Unknown {
        name: name.to_owned(),
        known: BUILT_IN
            .iter()
            .map(|(name, _)| *name)
            .collect::<Vec<_>>()
            .join(", "),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_built_in_track_builds() {
        for (name, _) in BUILT_IN {
            let track = find(name).unwrap_or_else(|e| panic!("{e}"));
            assert!(track.race_length > 500.0, "{name}: {}", track.race_length);
        }
    }

    #[test]
    fn generated_tracks_are_found_by_seed() {
        assert_eq!(find_spec("generated-3").unwrap(), generate(3));
        assert!(find_spec("generated-x").is_err());
    }

    #[test]
    fn unknown_track_lists_the_built_in_ones() {
        let err = find("monza").unwrap_err().to_string();
        assert!(err.contains("classic, oval, technical, long"), "{err}");
    }

    #[test]
    fn spec_round_trips_through_toml() {
        let spec = built_in("classic").unwrap();
        let back: TrackSpec = toml::from_str(&spec.to_toml()).unwrap();
        assert_eq!(back, spec);
    }
}
