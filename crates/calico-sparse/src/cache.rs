//! Index keys and the rulebook cache: layers that share a key share one rulebook within a forward pass.

use std::collections::HashMap;
use std::sync::Arc;

use crate::geometry::{ConvGeometry, ConvKind};
use crate::rulebook::Rulebook;
use crate::sites::Sites;
use crate::{Error, Result};

/// The name under which a layer stores or finds its rulebook (spconv's `indice_key`).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct IndexKey(String);

impl IndexKey {
    /// A key.
    pub fn new(name: impl Into<String>) -> Self {
        IndexKey(name.into())
    }

    /// The key's name.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl From<&str> for IndexKey {
    fn from(name: &str) -> Self {
        IndexKey::new(name)
    }
}

impl std::fmt::Display for IndexKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

/// The rulebooks of one forward pass by [`IndexKey`], passed explicitly from layer to layer (make a new one per
/// batch).
///
/// spconv's rules: submanifold layers with the same key reuse the first one's rulebook (it must be for the
/// same sites and geometry); a strided layer stores its rulebook under its key, which must be new; an inverse
/// layer reads the strided rulebook of its key and maps that layer's output sites back to its input sites.
#[derive(Debug, Default)]
pub struct RulebookCache {
    books: HashMap<IndexKey, Arc<Rulebook>>,
}

impl RulebookCache {
    /// An empty cache.
    pub fn new() -> Self {
        Self::default()
    }

    /// The rulebook stored under `key`.
    pub fn get(&self, key: &IndexKey) -> Option<&Arc<Rulebook>> {
        self.books.get(key)
    }

    /// The number of stored rulebooks.
    pub fn len(&self) -> usize {
        self.books.len()
    }

    /// Whether no rulebook is stored.
    pub fn is_empty(&self) -> bool {
        self.books.is_empty()
    }

    /// The rulebook of a submanifold or strided layer with `geometry` on `sites`, under `key` (built when the
    /// key is new or absent).
    pub(crate) fn rulebook(
        &mut self,
        key: Option<&IndexKey>,
        sites: &Arc<Sites>,
        geometry: ConvGeometry,
    ) -> Result<Arc<Rulebook>> {
        let Some(key) = key else {
            return Ok(Arc::new(Rulebook::new(sites, geometry)?));
        };
        let bad = |reason: String| Error::IndexKey {
            key: key.to_string(),
            reason,
        };
        if let Some(book) = self.books.get(key) {
            if geometry.kind() == ConvKind::Strided {
                return Err(bad(
                    "already used in this forward pass; a strided layer needs a key of its own".into(),
                ));
            }
            if book.geometry() != &geometry {
                return Err(bad(format!(
                    "holds a rulebook of {:?}, not of this layer's {geometry:?}",
                    book.geometry()
                )));
            }
            if !Arc::ptr_eq(book.input(), sites) {
                return Err(bad(
                    "holds a rulebook of other sites (use a new RulebookCache for each batch)".into(),
                ));
            }
            return Ok(book.clone());
        }
        let book = Arc::new(Rulebook::new(sites, geometry)?);
        self.books.insert(key.clone(), book.clone());
        Ok(book)
    }

    /// The strided rulebook under `key` whose output sites are `sites`, for an inverse layer with `kernel`.
    pub(crate) fn inverse(
        &self,
        key: &IndexKey,
        sites: &Arc<Sites>,
        kernel: [usize; 3],
    ) -> Result<Arc<Rulebook>> {
        let bad = |reason: &str| Error::IndexKey {
            key: key.to_string(),
            reason: reason.into(),
        };
        let book = self
            .books
            .get(key)
            .ok_or_else(|| bad("no strided layer stored a rulebook under it in this forward pass"))?;
        if book.geometry().kind() != ConvKind::Strided {
            return Err(bad(
                "holds a submanifold rulebook; an inverse layer needs a strided one",
            ));
        }
        if book.geometry().kernel() != kernel {
            return Err(bad("holds a rulebook of another kernel size"));
        }
        if !Arc::ptr_eq(book.output(), sites) {
            return Err(bad("its strided layer's output sites are not this input's sites"));
        }
        Ok(book.clone())
    }
}
