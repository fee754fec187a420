name: two_documents
version: 1
root: {skill: hold}
---
name: second
